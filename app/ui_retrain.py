"""The Retrain folder's widgets: which kept takes to train on, Retrain / Cancel, progress, losses.

The state lives in `app.retrain.RetrainManager`; this panel only shows it and records the
operator's wishes. Callbacks (viser's threads) never wait: Retrain validates and launches on a
short-lived thread, Cancel only signals the process. `refresh` runs on the UI refresh thread
(a few times a second): it polls the job, recounts the takes the filter selects (file attributes,
cached per file) and redraws the loss plot when an epoch has finished.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np

from app.retrain import Offer, RetrainStatus
from app.retrain_takes import OUTCOMES, TakeFilter, TakeFilterError
from crp.episode import ASSIST_MODES

TRAIN_RGB, EVAL_RGB = "#3f8fff", "#d62728"
IDLE_TEXT = "Trains a new CRP checkpoint on the kept takes the filter selects, in the background."


class RetrainPanel:
    """Builds the folder's contents on `gui` (call inside the Retrain folder).

    job: the RetrainManager (None: retraining is off); kept() -> the session's kept takes;
    controls(event) -> True for the client holding control; warn(text): a visible warning;
    on_use(event): "Use checkpoint" pressed.
    """

    def __init__(
        self,
        gui,
        job,
        kept: Callable[[], list[Path]],
        controls: Callable,
        warn: Callable[[str], None],
        on_use: Callable,
    ):
        self.job = job
        self._kept = kept
        self._controls = controls
        self._warn = warn
        self.offer: Offer | None = None  # the checkpoint the Use button loads
        self._note = ""  # what became of the last offer (loaded, failed to load)
        self._drawn: tuple[Path | None, int] = (None, 0)  # (run folder, epochs) the plot shows
        self.filter: TakeFilter | None = TakeFilter(frozenset(OUTCOMES) - {"failure"})
        self._filter_error = ""
        self.count = gui.add_markdown("")
        self.button = gui.add_button("Retrain", disabled=job is None)
        self.button.on_click(self._on_retrain)
        self.cancel = gui.add_button("Cancel training", color="red", visible=False)
        self.cancel.on_click(self._on_cancel)
        self.bar = gui.add_progress_bar(0.0, visible=False)
        self.md = gui.add_markdown(IDLE_TEXT)
        self.plot = gui.add_uplot(
            data=(np.zeros(1), np.zeros(1), np.zeros(1)),
            series=(
                {"label": "epoch"},
                {"label": "train", "stroke": TRAIN_RGB, "width": 1.5},
                {"label": "held-out", "stroke": EVAL_RGB, "width": 1.5},
            ),
            title="Loss per epoch (CRP chunk MSE, normalized)",
            scales={"x": {"time": False}, "y": {"auto": True}},
            legend={"show": True},
            aspect=2.0,
            visible=False,
        )
        self.use = gui.add_button("Use new checkpoint", visible=False)
        self.use.on_click(on_use)
        # below the run's widgets, so they stay in view while it runs
        with gui.add_folder("Takes to train on"):
            gui.add_markdown("Outcome (the Recording panel's mark):")
            self.outcomes = {o: gui.add_checkbox(o, o in self.filter.outcomes) for o in OUTCOMES}
            gui.add_markdown("Assist modes (a take that used an unticked mode is left out):")
            self.modes = {m: gui.add_checkbox(m, True) for m in ASSIST_MODES}
            self.with_tags = gui.add_text("With a tag", "", hint="comma-separated; empty: any tags")
            self.without_tags = gui.add_text("Without tags", "", hint="comma-separated, e.g. slip")
        # the filter's widgets by key (handles are not hashable) and the values the controller set
        self._widgets = {f"outcome:{o}": h for o, h in self.outcomes.items()}
        self._widgets |= {f"mode:{m}": h for m, h in self.modes.items()}
        self._widgets |= {"with": self.with_tags, "without": self.without_tags}
        self._values = {key: h.value for key, h in self._widgets.items()}
        for key, handle in self._widgets.items():
            handle.on_update(lambda e, key=key: self._on_filter(e, key))

    # --- callbacks: record the wish -------------------------------------------------------------
    def _on_filter(self, event, key: str) -> None:
        handle = self._widgets[key]
        if event.client_id is None:
            return
        if not self._controls(event):  # a watching browser: put its widget back
            handle.value = self._values[key]
            return
        self._values[key] = handle.value
        v = self._values
        try:
            self.filter = TakeFilter.from_text(
                [o for o in OUTCOMES if v[f"outcome:{o}"]],
                [m for m in ASSIST_MODES if v[f"mode:{m}"]],
                v["with"],
                v["without"],
            )
            self._filter_error = ""
        except TakeFilterError as exc:
            self.filter, self._filter_error = None, str(exc)

    def _on_retrain(self, event) -> None:
        if not self._controls(event) or self.job is None:
            return
        if self.filter is None:
            self._warn(f"retrain: {self._filter_error}")
            return
        kept, flt = list(self._kept()), self.filter
        # validating the takes reads every selected file (seconds for many): not on viser's thread
        threading.Thread(target=self._start, args=(kept, flt), name="retrain-start", daemon=True).start()

    def _start(self, kept: list[Path], flt: TakeFilter) -> None:
        try:
            self.job.start(kept, flt)
            self._note = ""
        except Exception as exc:  # the panel says why too (RetrainStatus.message)
            self._warn(f"retrain: {exc}")

    def _on_cancel(self, event) -> None:
        if self._controls(event) and self.job is not None:
            self.job.cancel()

    def loaded(self, text: str) -> None:
        """What the Use button did (shown under the run's message)."""
        self._note = text

    # --- the refresh thread ---------------------------------------------------------------------
    def refresh(self) -> None:
        if self.job is None:
            return
        status = self.job.poll()
        self._show_count()
        self.button.disabled = status.active
        self.cancel.visible = status.active
        self.cancel.disabled = status.state == "cancelling"
        self._show_progress(status)
        lines = [status.message or IDLE_TEXT] + ([self._note] if self._note else [])
        self.md.content = "\n\n".join(lines)
        offer = None if status.active else status.offer
        if offer != self.offer:
            self.offer = offer
            if offer is not None:
                self.use.label = offer.label
        self.use.visible = self.offer is not None

    def _show_count(self) -> None:
        if self.filter is None:
            self.count.content = f"**Filter:** {self._filter_error}"
            return
        sel = self.job.takes.select(self._kept(), self.filter)
        text = f"**{sel.summary()}**"
        if sel.total and not sel.selected:
            text += ": nothing to train on; widen the filter"
        self.count.content = text

    def _show_progress(self, status: RetrainStatus) -> None:
        p = status.progress
        self.bar.visible = p is not None
        if p is None:
            return
        self.bar.value = 100.0 * p.fraction
        self.bar.animated = status.active
        drawn = (self.job.run_dir, p.done)
        if drawn != self._drawn:
            self._drawn = drawn
            self.plot.visible = p.done > 0
            if p.done:
                x = np.arange(1, p.done + 1, dtype=np.float64)
                self.plot.data = (x, np.asarray(p.train_loss), np.asarray(p.eval_loss))
