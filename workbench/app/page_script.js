// The workbench page's own script (issue 17, items 4 and 5), run once per browser by
// page_script.py. viser draws the GUI; this only adds what a page with a real arm needs:
// 1. Escape presses "STOP robot" whatever has focus (a slider, a text field, the 3D view);
// 2. the STOP button is pinned to the top of the window, visible at every scroll position of the
//    panel;
// 3. keys pressed on a focused control (arrow keys on a slider) go to that control only, not also
//    to the 3D view's camera;
// 4. the page has a title, and every slider the accessible name of the label beside it.
(() => {
  if (window.__dloPageScript) return;
  window.__dloPageScript = true;
  const STOP_LABEL = "STOP robot";
  const CONTROL = 'input, textarea, select, button, [role="slider"], [role="checkbox"], [role="combobox"]';
  const stopButton = () =>
    [...document.querySelectorAll("button")].find((b) => b.textContent.trim() === STOP_LABEL);

  window.addEventListener("keydown", (event) => {
    if (event.key !== "Escape") return;
    const stop = stopButton();
    if (!stop) return;
    event.preventDefault();
    event.stopPropagation();
    stop.click();
  }, true);  // capture: before any control or the camera sees the key

  // viser's camera tracks held keys from a listener on the document and skips only form
  // elements, not a slider's thumb; a body listener runs after the control (React listens on its
  // root, inside the body) and before the document, and keeps the key there.
  document.body.addEventListener("keydown", (event) => {
    const target = event.target;
    if (target instanceof Element && target.closest(CONTROL)) event.stopPropagation();
  });

  document.title = "DLO insertion workbench";
  const nameSliders = () => {
    for (const thumb of document.querySelectorAll('[role="slider"]')) {
      if (thumb.getAttribute("aria-label")) continue;  // viser's Mantine sets it to ""
      // viser lays a control out as a row: its label, then the control; the row's first text is it.
      let row = thumb;
      for (let i = 0; i < 8 && row && !(row.previousElementSibling?.textContent?.trim()); i++) {
        row = row.parentElement;
      }
      const label = row?.previousElementSibling?.textContent?.trim();
      if (label) thumb.setAttribute("aria-label", label);
    }
  };

  const pin = () => {
    nameSliders();
    const stop = stopButton();
    if (!stop || stop.dataset.pinned) return;
    stop.dataset.pinned = "1";
    Object.assign(stop.style, {
      position: "fixed", top: "10px", left: "50%", transform: "translateX(-50%)",
      zIndex: "10000", width: "auto", minWidth: "12em", padding: "0 2em",
      boxShadow: "0 2px 8px rgba(0, 0, 0, 0.45)",
    });
  };
  new MutationObserver(pin).observe(document.body, { childList: true, subtree: true });
  pin();
})();
