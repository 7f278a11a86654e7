"""The dashboard in a real headless Chromium: what an operator sees while a fault is handled.

A real ``ftc serve`` (subprocess) with a tiny library, a real ``ftc simulate`` flying a plant through a
leak at 100 steps a second, and Debian's ``chromium`` driven by Selenium through ``/usr/bin/chromedriver``
(given explicitly: Selenium Manager never runs, nothing is downloaded). The test enters the key in the
page and asserts what a person would see: the plant listed in the fleet, its levels changing between two
reads, the mode reaching adapting, the adaptation's candidates with their scores, and the consolidated
policy in the library's lineage under the policy it was fine-tuned from.

Without chromium, chromedriver or selenium the test skips, saying which is missing, unless
``FTC_REQUIRE_BROWSER=1`` (set by ``.ci/run``), where a missing browser is a failure. Screenshots of
each view are saved in the test's temporary folder (``dashboard-*.png``).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.api.server import LiveServer

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
KEY = "browser-test-key"
PLANT = "ui-plant"
LIBRARY_FAULTS = ("nominal", "leaks-2", "pumps-1")
WAIT_S = 120.0


def _browser_or_skip() -> None:
    missing = [str(path) for path in (CHROMIUM, CHROMEDRIVER) if not path.exists()]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("the selenium package (pip install -e '.[dev]')")
    if missing:
        message = (
            f"no headless browser: {', '.join(missing)} missing "
            "(apt-get install chromium chromium-driver)"
        )
        if os.environ.get("FTC_REQUIRE_BROWSER") == "1":
            pytest.fail(message + " and FTC_REQUIRE_BROWSER=1")
        pytest.skip(message)


def build_library(database_url: str) -> None:
    """Schema at head plus one untrained policy per fault of LIBRARY_FAULTS (candidates to rank)."""
    import torch

    from library_store.migrate import upgrade
    from library_store.store import LibraryStore
    from service.rl.training import make_ppo
    from simulator.env import FuelTanksEnv

    torch.set_num_threads(1)
    upgrade(database_url)
    with LibraryStore.open(database_url) as store:
        for seed, name in enumerate(LIBRARY_FAULTS):
            model = make_ppo(FuelTanksEnv(), seed=seed, n_steps=100)
            store.add_policy(model, name=name, fault=name, training={"note": "untrained"})


@pytest.fixture(scope="module")
def controller(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    _browser_or_skip()
    root = tmp_path_factory.mktemp("browser-controller")
    database_url = f"sqlite:///{root / 'library.db'}"
    build_library(database_url)
    server = LiveServer(
        database_url=database_url,
        data_dir=root / "data",
        api_key=KEY,
        env_overrides={"FTC_BUFFER_STEPS": "100", "FTC_FINETUNE_STEPS": "1500", "FTC_LOG_LEVEL": "WARNING",
                       "FTC_ADAPTATION": "paper"},
    )
    server.start()
    yield server
    server.stop()


@pytest.fixture()
def browser() -> Iterator[Any]:
    _browser_or_skip()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})  # the page's console, for failures
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                     "--window-size=1400,1500", "--no-first-run", "--disable-extensions"):
        options.add_argument(argument)
    driver = webdriver.Chrome(service=Service(executable_path=str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


def fly(controller: LiveServer, scenario: Path) -> subprocess.Popen[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("FTC_")}
    env.update(FTC_API_KEY=KEY, OMP_NUM_THREADS="1")
    command = [
        sys.executable, "-m", "service.cli", "simulate", "--controller", controller.base_url,
        "--plant-id", PLANT, "--scenario", str(scenario), "--realtime", "100", "--transport", "ws",
    ]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def wait_for(condition: Callable[[], Any], what: str, timeout: float = WAIT_S) -> Any:
    """Poll ``condition`` until it returns something truthy (stale or missing elements count as not yet)."""
    from selenium.common.exceptions import NoSuchElementException, StaleElementReferenceException

    deadline = time.monotonic() + timeout
    while True:
        try:
            value = condition()
        except (NoSuchElementException, StaleElementReferenceException):
            value = None
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"the page never showed {what} within {timeout:.0f} s")
        time.sleep(0.1)


def texts(browser: Any, selector: str) -> list[str]:
    """The visible text of every element matching ``selector``, read in one go (nothing can go stale)."""
    script = (
        "return [...document.querySelectorAll(arguments[0])]"
        ".map((e) => (e.innerText ?? e.textContent).trim())"  # SVG text has no innerText
    )
    return browser.execute_script(script, selector)


def click(browser: Any, by: str, value: str) -> None:
    """Click an element, finding it again if the page redrew it meanwhile."""
    from selenium.common.exceptions import StaleElementReferenceException

    def attempt() -> bool:
        try:
            browser.find_element(by, value).click()
        except StaleElementReferenceException:
            return False
        return True

    wait_for(attempt, f"{value} to click", 10)


def test_an_operator_watches_a_fault_being_handled(
    controller: LiveServer, browser: Any, tmp_path: Path
) -> None:
    from selenium.webdriver.common.by import By

    scenario = tmp_path / "leak.yaml"
    scenario.write_text(
        "name: ui-leak\nseed: 3\nafter_adaptation: {episodes: 1, max_steps: 6000}\n"
        "events:\n  - step: 150\n    fault: leak in tank 0\n    diagnosis: {delay: 5}\n"
    )
    flight = fly(controller, scenario)
    try:
        find = browser.find_element
        browser.get(controller.base_url + "/ui")
        # the key, once: the page asks for it and keeps it for the tab
        key_box = wait_for(lambda: find(By.ID, "api-key"), "the key prompt")
        assert key_box.is_displayed()
        key_box.send_keys("not-the-key")
        find(By.ID, "key-submit").click()
        wait_for(lambda: "refused" in find(By.ID, "key-error").text, "a refused key")
        key_box.clear()
        key_box.send_keys(KEY)
        find(By.ID, "key-submit").click()

        # Fleet: the plant is listed, live
        row = f'#fleet-table tr[data-plant="{PLANT}"]'
        wait_for(lambda: PLANT in " ".join(texts(browser, row)), "the plant in the fleet")
        wait_for(lambda: texts(browser, "#live-status") == ["live"], "the push channel open")
        time.sleep(0.5)
        browser.save_screenshot(str(tmp_path / "dashboard-fleet.png"))

        # Plant: the levels change between two reads
        click(browser, By.LINK_TEXT, PLANT)
        levels = "#tanks .level-value"
        first = wait_for(
            lambda: (shown := texts(browser, levels)) and all(t.endswith(" m") for t in shown) and shown,
            "the tank levels",
        )
        assert len(first) == 6
        time.sleep(1.0)
        second = texts(browser, levels)
        assert second != first, (first, second)
        assert len(texts(browser, "#tanks .valve[data-state]")) == 6
        # the mode reaches adapting: the chart's marks list the diagnosis and every mode change
        wait_for(lambda: texts(browser, "#marks li.mark-diagnosis"), "the diagnosis mark")
        wait_for(lambda: texts(browser, '#marks li[data-label="adapting"]'), "the mode reaching adapting")
        deficit = '#components .row[data-component="deficit"]'
        wait_for(lambda: texts(browser, deficit), "the reward components")
        assert "m³" in texts(browser, "#episode-supplied")[0]
        time.sleep(1.5)  # a little of the adaptation on the chart
        browser.save_screenshot(str(tmp_path / "dashboard-plant.png"))

        # Adaptation: every candidate with its score, the choice marked
        click(browser, By.ID, "plant-adaptation")
        rows = "#candidate-table tr.candidate"
        wait_for(lambda: len(texts(browser, rows)) == len(LIBRARY_FAULTS), "every candidate")
        names = texts(browser, rows + " td:nth-child(2)")
        assert sorted(names) == sorted(LIBRARY_FAULTS)
        for score in texts(browser, rows + " td.score"):
            float(score)  # a number is shown for each
        assert len(texts(browser, "#candidate-table tr.chosen")) == 1
        assert "leak" in texts(browser, "#diagnosis")[0]
        wait_for(lambda: "PPO updates" in " ".join(texts(browser, "#finetune")), "fine-tuning progress")

        output, _ = flight.communicate(timeout=600)
        assert flight.returncode == 0, output
        consolidated = "#consolidated"
        wait_for(lambda: "child of" in " ".join(texts(browser, consolidated)), "the consolidated policy", 30)
        browser.save_screenshot(str(tmp_path / "dashboard-adaptation.png"))

        # Library: the consolidated policy under its parent, and the distance heat map
        click(browser, By.ID, "nav-library")
        child = wait_for(lambda: texts(browser, "#lineage li li[data-policy]"), "a parent -> child lineage")
        assert PLANT in child[0]  # the consolidated policy is named after the plant
        wait_for(lambda: "normalised" in " ".join(texts(browser, "#distances-status")), "the heat map")
        browser.save_screenshot(str(tmp_path / "dashboard-library.png"))
    except BaseException:
        browser.save_screenshot(str(tmp_path / "failure.png"))
        console = "\n".join(str(entry) for entry in browser.get_log("browser"))
        print(f"page console:\n{console}\nscreenshot: {tmp_path / 'failure.png'}")
        print(f"server log:\n{controller.log()}")
        raise
    finally:
        if flight.poll() is None:
            flight.kill()
            flight.communicate()
    for view in ("fleet", "plant", "adaptation", "library"):
        assert (tmp_path / f"dashboard-{view}.png").stat().st_size > 10_000
