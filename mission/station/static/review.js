// The review grid's selection, keyboard shortcuts (? shows them) and the link between cards and map points.
// Decisions are the bulk form's own buttons, so the page works the same without this script.
(function () {
  'use strict';
  const form = document.getElementById('bulk');
  if (!form) return;
  const cards = Array.from(document.querySelectorAll('#queue article.sighting'));
  const count = document.getElementById('selected-count');
  const help = document.getElementById('help');
  let cursor = cards.length ? 0 : -1;

  const box = (card) => card.querySelector('input.pick');
  const selected = () => cards.filter((card) => box(card).checked);

  function refresh() {
    cards.forEach((card, index) => {
      card.classList.toggle('selected', box(card).checked);
      card.classList.toggle('cursor', index === cursor);
    });
    count.textContent = selected().length + ' selected';
  }

  function point(card) {
    return document.getElementById('pt-' + card.dataset.id);
  }

  function hot(card, on) {
    card.classList.toggle('hot', on);
    const dot = point(card);
    if (dot) dot.classList.toggle('hot', on);
  }

  function moveTo(index) {
    if (!cards.length) return;
    if (cursor >= 0) hot(cards[cursor], false);
    cursor = Math.min(Math.max(index, 0), cards.length - 1);
    cards[cursor].scrollIntoView({ block: 'nearest' });
    hot(cards[cursor], true);
    refresh();
  }

  // A decision key acts on the selection, or on the current card when nothing is selected.
  function selectionOrCursor() {
    if (!selected().length && cursor >= 0) box(cards[cursor]).checked = true;
    refresh();
    return selected().length > 0;
  }

  function decide(buttonId) {
    if (selectionOrCursor()) form.requestSubmit(document.getElementById(buttonId));
  }

  cards.forEach((card, index) => {
    card.addEventListener('click', (event) => {
      if (event.target.closest('a')) return;
      if (event.target !== box(card)) box(card).checked = !box(card).checked;
      moveTo(index);
    });
    card.addEventListener('mouseenter', () => hot(card, true));
    card.addEventListener('mouseleave', () => hot(card, index === cursor));
    const dot = point(card);
    if (dot) {
      dot.addEventListener('mouseenter', () => hot(card, true));
      dot.addEventListener('mouseleave', () => hot(card, index === cursor));
    }
  });

  // A filter applies as soon as it is picked: one action, not two.
  document.querySelectorAll('#filters select').forEach((select) => {
    select.addEventListener('change', () => select.form.requestSubmit());
  });

  function typing(element) {
    return element.matches('textarea, select, input:not([type=checkbox]):not([type=radio])');
  }

  document.addEventListener('keydown', (event) => {
    if (event.ctrlKey || event.metaKey || event.altKey) return;
    if (typing(event.target)) {
      if (event.key === 'Escape') event.target.blur();
      return;
    }
    const actions = {
      j: () => moveTo(cursor + 1),
      k: () => moveTo(cursor - 1),
      x: () => { if (cursor >= 0) { box(cards[cursor]).checked = !box(cards[cursor]).checked; refresh(); } },
      A: () => {
        const all = selected().length < cards.length;
        cards.forEach((card) => { box(card).checked = all; });
        refresh();
      },
      a: () => decide('bulk-assign-guess'),
      r: () => decide('bulk-reject'),
      v: () => { if (document.getElementById('bulk-validate')) decide('bulk-validate'); },
      n: () => { if (selectionOrCursor()) document.getElementById('bulk-name').focus(); },
      o: () => { if (cursor >= 0) cards[cursor].querySelector('a.open').click(); },
      Enter: () => { if (cursor >= 0) cards[cursor].querySelector('a.open').click(); },
      '[': () => { const link = document.getElementById('prev'); if (link) link.click(); },
      ']': () => { const link = document.getElementById('next'); if (link) link.click(); },
      '?': () => { help.hidden = !help.hidden; },
      Escape: () => { help.hidden = true; cards.forEach((card) => { box(card).checked = false; }); refresh(); },
    };
    const action = actions[event.key];
    if (!action) return;
    event.preventDefault(); // the key is a command: it must not also type into a box it focuses
    action();
  });

  form.addEventListener('change', refresh);
  if (cursor >= 0) moveTo(0);
}());
