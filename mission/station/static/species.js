// Species picked from the catalogue by name: each .picker's search box suggests the catalogue species whose
// scientific or vernacular name (or id) holds what was typed, and fills the hidden species_id with the choice.
// A catalogue of a usual size comes with the page (data-catalogue), so the search answers at once; a larger
// one is searched on the station as one types (data-search, the catalogue's /api/species?q=).
(function () {
  'use strict';

  function label(species) {
    return species.vernacular ? species.name + ' (' + species.vernacular + ')' : species.name;
  }

  function setUp(picker) {
    const catalogue = picker.dataset.catalogue ? JSON.parse(picker.dataset.catalogue) : null;
    let asked = 0;
    const search = picker.querySelector('.species-search');
    const hidden = picker.querySelector('input[type=hidden]');
    const list = picker.querySelector('.suggestions');
    let shown = [];
    let active = -1;

    function choose(species) {
      hidden.value = species.id;
      search.value = label(species);
      list.hidden = true;
      picker.dispatchEvent(new CustomEvent('species-chosen', { bubbles: true, detail: species }));
    }

    function render() {
      const typed = search.value.trim().toLowerCase();
      if (catalogue) {
        show(catalogue.filter((s) => !typed || label(s).toLowerCase().includes(typed)
          || s.id.toLowerCase().includes(typed)).slice(0, 30));
        return;
      }
      const ask = ++asked;
      fetch(picker.dataset.search + '?limit=30&q=' + encodeURIComponent(typed))
        .then((response) => response.json())
        .then((found) => {
          if (ask !== asked) return; // an answer to what was typed before
          show(found.map((s) => ({
            id: s.species_id, name: s.scientific_name, vernacular: s.vernacular_name || '',
          })));
        });
    }

    function show(found) {
      shown = found;
      list.replaceChildren(...shown.map((species, index) => {
        const item = document.createElement('span');
        item.setAttribute('role', 'option');
        item.textContent = label(species);
        item.dataset.speciesId = species.id;
        if (index === active) item.className = 'active';
        // mousedown, not click: the box's blur would hide the list before a click lands.
        item.addEventListener('mousedown', (event) => { event.preventDefault(); choose(species); });
        return item;
      }));
      list.hidden = shown.length === 0;
    }

    search.addEventListener('focus', () => { search.select(); active = -1; render(); });
    search.addEventListener('input', () => { hidden.value = ''; active = 0; render(); });
    search.addEventListener('blur', () => {
      list.hidden = true;
      if (!hidden.value && shown.length === 1) choose(shown[0]);
    });
    search.addEventListener('keydown', (event) => {
      if (list.hidden) return;
      if (event.key === 'ArrowDown' || event.key === 'ArrowUp') {
        event.preventDefault();
        active = (active + (event.key === 'ArrowDown' ? 1 : shown.length - 1)) % shown.length;
        show(shown);
      } else if (event.key === 'Enter' && shown[Math.max(active, 0)]) {
        event.preventDefault(); // a choice, not the form's submission
        choose(shown[Math.max(active, 0)]);
      } else if (event.key === 'Escape') {
        list.hidden = true;
      }
    });
  }

  document.querySelectorAll('.picker').forEach(setUp);
}());
