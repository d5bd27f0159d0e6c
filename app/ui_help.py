"""What the studio's panel tells a newcomer: the colour legend and the keyboard shortcuts.

viser sends no key events to Python, so the shortcuts are a small script in the page (an HTML
element's image error handler, which React's innerHTML runs; a <script> tag would not) that
clicks the same buttons and dropdown the operator would: every press goes through the same
callbacks and control hand-over as a click. Space and digits are ignored while typing in a
field; Esc always engages the E-stop (never releases it).
"""

from __future__ import annotations

import html
import json

from app.ui_scene import GHOST_CMD_RGB, GHOST_CRP_RGB
from teleop.assist import MODES

SHORTCUTS = (("Space", "Record / Stop"), ("Esc", "E-STOP (engage only)")) + tuple(
    (str(i + 1), f"Assist: {m}") for i, m in enumerate(MODES)
)


def _hex(rgb) -> str:
    return "#" + "".join(f"{int(c):02x}" for c in rgb)


LEGEND = (
    f'<span style="color:{_hex(GHOST_CMD_RGB)}">■</span> blue ghost: your command q_cmd · '
    f'<span style="color:{_hex(GHOST_CRP_RGB)}">■</span> orange ghost: the target sent (CRP modes) · '
    "solid dark hand (grey fingertip pads): the hand as simulated / measured · "
    "fingertip dots: grey = no press, red = pressing "
    "(contact force in sim, motor current on a real hand)"
)

KEYS_JS = """
if (!window.__catKeys) { window.__catKeys = true;
  const byText = (t) => [...document.querySelectorAll('button')].find(b => b.innerText.trim() === t);
  const modes = MODES_JSON;
  window.addEventListener('keydown', (e) => {
    const el = e.target, tag = (el && el.tagName) || '';
    const typing = tag === 'INPUT' || tag === 'TEXTAREA' || tag === 'SELECT' || (el && el.isContentEditable);
    if (e.key === 'Escape') { const b = byText('E-STOP'); if (b) { b.click(); } return; }
    if (typing || e.ctrlKey || e.metaKey || e.altKey) return;
    if (e.key === ' ') {
      const b = byText('Record') || byText('Stop');
      if (b) { e.preventDefault(); e.stopPropagation(); b.click(); }
      return;
    }
    const i = '123456789'.indexOf(e.key);
    if (i < 0 || i >= modes.length) return;
    const label = [...document.querySelectorAll('label')].find(l => l.innerText.trim() === 'Assist');
    const row = label && label.closest('.mantine-Flex-root');
    const box = row && row.querySelector('input[role=combobox]');
    if (!box) return;
    e.preventDefault();
    box.click();
    let tries = 0;  // the options render a moment later (longer on a busy machine): wait up to 3 s
    const pick = () => {
      const opt = [...document.querySelectorAll('[role=option]')].find(o => o.innerText.trim() === modes[i]);
      if (opt) { opt.click(); } else if (++tries < 60) { setTimeout(pick, 50); } else { box.click(); }
    };
    setTimeout(pick, 0);
  }, true);
}
"""


def shortcuts_html(modes=MODES) -> str:
    """The shortcut list and the script behind it (`KEYS_JS`), as one HTML element's content."""
    js = KEYS_JS.replace("MODES_JSON", json.dumps(list(modes)))
    items = "".join(f"<li><b>{html.escape(k)}</b>: {html.escape(v)}</li>" for k, v in SHORTCUTS)
    return (
        f'<div style="font-size:0.85em"><b>Keyboard shortcuts</b><ul style="margin:0">{items}</ul></div>'
        f'<img src="data:," alt="" style="display:none" onerror="{html.escape(js, quote=True)}">'
    )
