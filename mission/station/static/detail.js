// An individual's page: the photo zooms (wheel or click, at the pointer) and pans (drag) with its detector box,
// a thumbnail shows that photo, and the decision's radio follows what the reviewer fills in.
(function () {
  'use strict';
  const viewer = document.getElementById('viewer');
  const stage = document.getElementById('stage');
  const photo = document.getElementById('photo');
  const frame = document.getElementById('photo-box');
  const MAX_SCALE = 8;
  let scale = 1;
  let tx = 0;
  let ty = 0;
  let drag = null;

  function apply() {
    // Keep the photo covering the viewer: no pan past its edges.
    const w = viewer.clientWidth;
    const h = viewer.clientHeight;
    tx = Math.min(0, Math.max(w - w * scale, tx));
    ty = Math.min(0, Math.max(h - h * scale, ty));
    stage.style.transform = 'translate(' + tx + 'px,' + ty + 'px) scale(' + scale + ')';
    viewer.classList.toggle('zoomed', scale > 1);
    viewer.dataset.scale = scale.toFixed(3);
  }

  function zoomAt(factor, x, y) {
    const next = Math.min(MAX_SCALE, Math.max(1, scale * factor));
    // The point under the pointer stays where it is.
    tx = x - (x - tx) * next / scale;
    ty = y - (y - ty) * next / scale;
    scale = next;
    apply();
  }

  function reset() { scale = 1; tx = 0; ty = 0; apply(); }

  function local(event) {
    const rect = viewer.getBoundingClientRect();
    return [event.clientX - rect.left, event.clientY - rect.top];
  }

  if (viewer) {
    viewer.addEventListener('wheel', (event) => {
      event.preventDefault();
      zoomAt(event.deltaY < 0 ? 1.25 : 0.8, ...local(event));
    }, { passive: false });
    viewer.addEventListener('pointerdown', (event) => {
      drag = { x: event.clientX, y: event.clientY, moved: false };
    });
    viewer.addEventListener('pointermove', (event) => {
      if (!drag || scale === 1) return;
      const dx = event.clientX - drag.x;
      const dy = event.clientY - drag.y;
      if (Math.abs(dx) + Math.abs(dy) > 2) drag.moved = true;
      tx += dx; ty += dy; drag.x = event.clientX; drag.y = event.clientY;
      apply();
    });
    viewer.addEventListener('pointerup', () => {
      if (drag) viewer.dataset.dragged = drag.moved ? '1' : '';
      drag = null;
    });
    viewer.addEventListener('click', (event) => {
      if (!viewer.dataset.dragged && event.detail === 1) zoomAt(2, ...local(event));
    });
    viewer.addEventListener('dblclick', reset);
    document.addEventListener('keydown', (event) => {
      if (event.target.matches('input, textarea, select')) return;
      const rect = viewer.getBoundingClientRect();
      if (event.key === '+' || event.key === '=') zoomAt(1.5, rect.width / 2, rect.height / 2);
      else if (event.key === '-') zoomAt(1 / 1.5, rect.width / 2, rect.height / 2);
      else if (event.key === '0') reset();
    });
  }

  document.querySelectorAll('#photos img.burst').forEach((thumb) => {
    thumb.addEventListener('click', () => {
      if (!photo) return;
      photo.src = thumb.src;
      frame.style.cssText = thumb.dataset.box || 'display:none';
      document.querySelectorAll('#photos img.burst').forEach((t) => t.classList.toggle('shown', t === thumb));
      reset();
    });
  });

  const name = document.getElementById('scientific-name');
  if (name) name.addEventListener('input', () => { document.getElementById('action-confirm').checked = true; });
  document.addEventListener('species-chosen', () => {
    const assign = document.getElementById('action-assign');
    if (assign) assign.checked = true;
  });
}());
