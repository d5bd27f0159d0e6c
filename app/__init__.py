"""CAT Studio: the studio app (CLI, UI, loop, assist modes, telemetry, recorder)."""
