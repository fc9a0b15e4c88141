"""Layout checks for the real-Chromium page tests: is each element the user must see whole
inside the viewport, not cut by an ancestor's overflow, and not covered by another one?

``layout_problems(page, selectors)`` returns a list of sentences (empty when the layout is fine),
so a test can ``assert not problems, problems`` and the failure says what is wrong where. An
element that is hidden (``display: none``, zero size) is reported as "not visible": pass only
selectors that must be visible on the screen under test.

Geometry is measured by the browser itself (``getBoundingClientRect``), in CSS pixels of the
viewport; one pixel of slack absorbs sub-pixel rounding.
"""

from __future__ import annotations

from typing import Any

__all__ = ["font_px", "layout_problems"]

_MEASURE = r"""
(selectors) => {
  const SLACK = 1;
  const out = [];
  const vw = document.documentElement.clientWidth, vh = document.documentElement.clientHeight;
  const boxes = [];
  const clippers = (el) => {
    const list = [];
    const top = [document.body, document.documentElement];
    for (let p = el.parentElement; p && !top.includes(p); p = p.parentElement) {
      const s = getComputedStyle(p);
      if (s.overflowX !== 'visible' || s.overflowY !== 'visible') list.push(p);
    }
    return list;
  };
  const name = (el, sel) => sel + (el.id ? ` (#${el.id})` : '');
  for (const sel of selectors) {
    const els = Array.from(document.querySelectorAll(sel));
    if (!els.length) { out.push(`${sel}: no such element`); continue; }
    for (const el of els) {
      const r = el.getBoundingClientRect();
      const s = getComputedStyle(el);
      if (r.width < 1 || r.height < 1 || s.visibility === 'hidden' || s.display === 'none') {
        out.push(`${name(el, sel)}: not visible (${Math.round(r.width)}x${Math.round(r.height)})`);
        continue;
      }
      if (r.left < -SLACK || r.top < -SLACK || r.right > vw + SLACK || r.bottom > vh + SLACK) {
        out.push(`${name(el, sel)}: outside the ${vw}x${vh} viewport at ` +
                 `[${Math.round(r.left)},${Math.round(r.top)},${Math.round(r.right)},${Math.round(r.bottom)}]`);
      }
      for (const p of clippers(el)) {
        const q = p.getBoundingClientRect();
        if (r.left < q.left - SLACK || r.top < q.top - SLACK ||
            r.right > q.right + SLACK || r.bottom > q.bottom + SLACK) {
          out.push(`${name(el, sel)}: cut by its ancestor <${p.tagName.toLowerCase()}` +
                   `${p.id ? ' id=' + p.id : ''}${p.className ? ' class=' + p.className : ''}> (overflow)`);
          break;
        }
      }
      if (el.scrollWidth > el.clientWidth + SLACK && getComputedStyle(el).overflowX !== 'visible') {
        out.push(`${name(el, sel)}: its own content is cut horizontally ` +
                 `(${el.scrollWidth} > ${el.clientWidth})`);
      }
      boxes.push([name(el, sel), el, r]);
    }
  }
  for (let i = 0; i < boxes.length; i++) {
    for (let j = i + 1; j < boxes.length; j++) {
      const [na, ea, a] = boxes[i], [nb, eb, b] = boxes[j];
      if (ea.contains(eb) || eb.contains(ea)) continue;
      const w = Math.min(a.right, b.right) - Math.max(a.left, b.left);
      const h = Math.min(a.bottom, b.bottom) - Math.max(a.top, b.top);
      if (w > SLACK && h > SLACK) out.push(`${na} and ${nb} overlap by ${Math.round(w)}x${Math.round(h)} px`);
    }
  }
  return out;
}
"""


def layout_problems(page: Any, selectors: list[str]) -> list[str]:
    """Every element matching each selector must be visible, inside the viewport, uncut by an
    ancestor with ``overflow`` other than visible, and not overlapping another listed element
    (an element and its own descendants may overlap)."""
    problems: list[str] = page.evaluate(_MEASURE, selectors)
    return problems


def font_px(page: Any, selector: str) -> float:
    """The computed font size of the first element matching ``selector``, in CSS pixels."""
    size: str = page.eval_on_selector(selector, "el => getComputedStyle(el).fontSize")
    return float(size.removesuffix("px"))
