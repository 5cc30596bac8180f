"""A reviewer clearing the review queue in a real browser with bulk selection and shortcuts, every action
counted: the review-effort figure (the browser test and ``bench/review_effort.py``).

An action is one click, one key press, or typing one text into a field (the user name, a species name).
The reviewer works the grid as it is meant to be worked: new species first (the grid's default order), each
confirmed with ``n``, its name and Enter; false detections clicked and rejected with ``r``; an individual
the detector named wrongly opened and assigned by searching the right name; then every remaining one on
the page selected with shift-A and assigned to the detector's guess with ``a``.
"""

from __future__ import annotations

from dataclasses import dataclass

from tests.mission.station._review_queue import Truth


@dataclass
class Plan:
    """The decision a reviewer makes on one individual: ``action`` ('assign', 'confirm_new', 'reject'),
    ``species_id`` (assign) or ``scientific_name`` (confirm_new), and the species' name to search for."""

    action: str
    species_id: str | None = None
    scientific_name: str | None = None
    search: str | None = None


class CountingBrowser:
    """A selenium driver whose every reviewer action is counted in ``actions``."""

    def __init__(self, driver, base: str, timeout_s: float = 15.0) -> None:
        self.driver, self.base, self.timeout_s = driver, base.rstrip("/"), timeout_s
        self.actions = 0

    def find(self, css: str):
        from selenium.webdriver.common.by import By

        return self.driver.find_element(By.CSS_SELECTOR, css)

    def all(self, css: str) -> list:
        from selenium.webdriver.common.by import By

        return self.driver.find_elements(By.CSS_SELECTOR, css)

    def click(self, css: str) -> None:
        self.actions += 1
        self.find(css).click()

    def type(self, css: str, text: str) -> None:
        self.actions += 1
        self.find(css).send_keys(text)

    def key(self, key: str) -> None:
        """One key press on the page (a shortcut, or Enter in the focused field)."""
        from selenium.webdriver.common.action_chains import ActionChains

        self.actions += 1
        ActionChains(self.driver).send_keys(key).perform()

    def loaded(self, before) -> None:
        """Wait until the page ``before`` (an element of it) has been replaced by a loaded one."""
        from selenium.common.exceptions import StaleElementReferenceException, WebDriverException
        from selenium.webdriver.support.ui import WebDriverWait

        def replaced(_driver) -> bool:
            try:
                before.is_enabled()
            except StaleElementReferenceException:
                return True
            return False

        # Mid-navigation chromedriver may answer any call with another error ("unhandled inspector error"):
        # the old page is on its way out, so that means "not yet" and the wait asks again.
        wait = WebDriverWait(self.driver, self.timeout_s, ignored_exceptions=(WebDriverException,))
        wait.until(replaced)
        wait.until(lambda d: d.execute_script("return document.readyState") == "complete")


def plans_from_truth(truth: dict[str, Truth], names: dict[str, str]) -> dict[str, Plan]:
    """The reviewer's decisions for a queue of known truth (``names``: scientific name by species id)."""
    return {
        sighting_id: Plan(t.action, t.species_id, t.scientific_name, names.get(t.species_id or ""))
        for sighting_id, t in truth.items()
    }


def default_plan(card_is_novel: bool, index: int) -> Plan:
    """What a reviewer without other knowledge decides: a possible new species is confirmed under a
    provisional name, a catalogue match is assigned to the detector's guess."""
    if card_is_novel:
        return Plan("confirm_new", scientific_name=f"Species sp. nov. {index + 1}")
    return Plan("assign")


def clear_queue(browser: CountingBrowser, username: str, password: str, plans: dict[str, Plan] | None = None,
                max_rounds: int = 200) -> int:  # fmt: skip
    """Log in and decide every pending individual; the number of actions it took.

    Args:
        plans: the decision per individual; one not in it gets :func:`default_plan` ('assign' keeps the
            detector's guess unless ``species_id`` names another species).
    """
    plans = plans or {}
    browser.driver.get(browser.base + "/")
    browser.type("#username", username)
    browser.type("#password", password)
    body = browser.find("body")
    browser.click("#login")
    browser.loaded(body)
    confirmed = 0
    for _ in range(max_rounds):
        cards = [
            (card.get_attribute("data-id"), card.get_attribute("data-novel") == "1", card)
            for card in browser.all("#queue article.sighting")
        ]
        if not cards:
            return browser.actions
        plan_of = {sid: plans.get(sid) or default_plan(novel, confirmed) for sid, novel, _ in cards}
        body = browser.find("body")
        first_id, first_novel, _ = cards[0]
        first = plan_of[first_id]
        rejects = [card for sid, _, card in cards if plan_of[sid].action == "reject"]
        guess = {sid: card.get_attribute("data-guess") for sid, _, card in cards}
        renamed = [
            sid for sid, novel, _ in cards
            if plan_of[sid].action == "assign" and plan_of[sid].species_id
            and (novel or plan_of[sid].species_id != guess[sid])
        ]  # fmt: skip
        if first.action == "confirm_new":
            # The cursor starts on the first card: n, the name, Enter; others of the species clicked first.
            group = [card for sid, _, card in cards if plan_of[sid] == first]
            if len(group) > 1:
                for card in group:
                    browser.actions += 1
                    card.find_element("css selector", ".name").click()
            browser.key("n")
            browser.type("#bulk-name", first.scientific_name)
            browser.key("\ue007")  # Enter
            confirmed += 1
        elif rejects:
            for card in rejects:
                browser.actions += 1
                card.find_element("css selector", ".name").click()
            browser.key("r")
        elif renamed:
            plan = plan_of[renamed[0]]
            group = [sid for sid in renamed if plan_of[sid].species_id == plan.species_id]
            if len(group) == 1:
                # One individual: its own page, the guess preselected, the right name searched.
                browser.click(f'article[data-id="{group[0]}"] a.open')
                browser.loaded(body)
                body = browser.find("body")
                picker = "species"
            else:
                for sighting_id in group:
                    browser.click(f'article[data-id="{sighting_id}"] .name')
                picker = "bulk-species"
            browser.click(f"#{picker}-search")
            browser.type(f"#{picker}-search", plan.search or plan.species_id)
            browser.click(f'#{picker}-suggestions [data-species-id="{plan.species_id}"]')
            browser.click("#submit-decision" if picker == "species" else "#bulk-assign")
        else:
            browser.key("A")
            browser.key("a")
        browser.loaded(body)
    raise AssertionError(f"the queue was not cleared in {max_rounds} rounds")
