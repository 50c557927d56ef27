"""The live view in a real browser: headless Chromium (Debian's ``chromium`` and
``chromium-driver``, which ``make test`` installs as root) driven by Selenium, against
``aapf-view`` serving a live cell (planner, sim robot, perception as processes).

Chromium renders WebGL in software here (no GPU), on the same two cores as the cell: every
WebDriver command takes seconds, so the page is read with a few scripts and generous timeouts.
"""

from __future__ import annotations

import io
import os
import shutil
import signal
import threading
import time
from contextlib import ExitStack

import numpy as np
import pytest
from support import endpoint, free_port, open_session, running

from aapf_service.client import PlannerClient
from aapf_service.demo import goal_of
from aapf_service.kinematics import RobotModel
from aapf_service.protocol import GoalRequest, Keys, decode_goal, decode_joint_state
from aapf_service.scene import load_scene
from aapf_service.view.scene3d import SOURCE_HUES

CHROMIUM = shutil.which("chromium")
CHROMEDRIVER = shutil.which("chromedriver")
try:
    import selenium  # noqa: F401

    SELENIUM = True
except ImportError:
    SELENIUM = False

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(
        not (CHROMIUM and CHROMEDRIVER and SELENIUM),
        reason="no browser here: make test installs Debian's chromium and chromium-driver "
        "(as root) and selenium (the dev extra); install them to run the browser test",
    ),
]

NO_SCENE = "(pick a scene's goal)"
PAGE_TIMEOUT = 90.0


def browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for argument in (
        "--headless=new",
        "--no-sandbox",  # root in a container
        "--disable-gpu",
        "--enable-unsafe-swiftshader",  # WebGL in software: there is no GPU
        "--disable-dev-shm-usage",
        "--window-size=1100,700",
    ):
        options.add_argument(argument)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_script_timeout(60)
    driver.set_page_load_timeout(60)
    return driver


def panel(driver) -> dict:
    """What the page's panel shows: the State field and the status text."""
    return driver.execute_script(
        """
        const all = Array.from(document.querySelectorAll('*'));
        const at = all.findIndex(
            e => e.childElementCount === 0 && e.textContent.trim() === 'State');
        const field = at < 0 ? null : all.slice(at).find(e => e.tagName === 'INPUT');
        return {state: field ? field.value : null, text: document.body.innerText};
        """
    )


def wait_page(driver, predicate, timeout, what):
    deadline = time.monotonic() + timeout
    shown = None
    while time.monotonic() < deadline:
        shown = panel(driver)
        if predicate(shown):
            return shown
        time.sleep(1.0)
    raise AssertionError(f"the page never showed {what} in {timeout} s: {shown}")


def rendered(png: bytes) -> tuple[float, int, float]:
    """Of the 3-D area of a screenshot: the share of pixels that are not the background, how
    many colours it holds, and the share in the hue of the first obstacle source."""
    from PIL import Image

    image = Image.open(io.BytesIO(png)).convert("RGB")
    width = image.size[0]
    scene = image.crop((0, 0, int(0.7 * width), image.size[1]))
    rgb = np.asarray(scene).reshape(-1, 3)
    background = np.median(rgb, axis=0)
    drawn = np.mean(np.abs(rgb.astype(int) - background).sum(axis=1) > 30)
    colours = len(np.unique(rgb // 8, axis=0))
    hsv = np.asarray(scene.convert("HSV")).reshape(-1, 3) / 255.0
    hue_gap = np.abs((hsv[:, 0] - SOURCE_HUES[0] + 0.5) % 1.0 - 0.5)
    obstacles = np.mean((hue_gap < 0.04) & (hsv[:, 1] > 0.25) & (hsv[:, 2] > 0.3))
    return float(drawn), colours, float(obstacles)


def test_the_view_in_a_browser_renders_the_cell_and_sends_a_scene_goal_the_arm_follows(tmp_path):
    """A browser loads ``aapf-view``'s page on a live cell: the scene renders (a screenshot
    that is not blank, with the obstacle spheres in their source's colour), the panel's State
    is the status topic's; the printer goal picked from the page's list arrives on
    ``{ns}/goal`` as the scene's goal, the arm converges there, and the page says so.
    ``aapf-view`` then exits 0 on SIGINT."""
    port, web_port = free_port(), free_port()
    keys = Keys("ur5")
    robot = RobotModel()
    printer = goal_of("printer", robot)
    goals: list[GoalRequest] = []
    grasp: list[np.ndarray] = []
    lock = threading.Lock()

    def on_goal(sample) -> None:
        message = decode_goal(str(sample.key_expr), sample.payload.to_bytes())
        if isinstance(message, GoalRequest):
            with lock:
                goals.append(message)

    def on_state(sample) -> None:
        state = decode_joint_state(str(sample.key_expr), sample.payload.to_bytes())
        with lock:
            grasp[:] = [np.array(state.position)]

    view_log = tmp_path / "view.log"
    with ExitStack() as stack:
        stack.enter_context(
            running(["-m", "aapf_service", "--listen", endpoint(port)], tmp_path / "planner.log")
        )
        for args, name in (
            (["-m", "sim_robot", "--scene", "printer"], "sim"),
            (["-m", "sim_robot.perception", "--scene", "printer"], "perception"),
        ):
            stack.enter_context(
                running([*args, "--connect", endpoint(port)], tmp_path / f"{name}.log")
            )
        view = stack.enter_context(
            running(
                ["-m", "aapf_service.view", "--port", str(web_port), "--connect", endpoint(port)],
                view_log,
            )
        )
        session = stack.enter_context(open_session(port))
        client = PlannerClient(session, keys)
        for subscriber in (
            session.declare_subscriber(keys.goal, on_goal),
            session.declare_subscriber(keys.joint_states, on_state),
        ):
            stack.callback(subscriber.undeclare)
        spheres = len(load_scene("printer").obstacles)
        ready = client.wait_for(
            lambda s: s["state"] == "idle" and s.get("obstacles", 0) >= spheres, 60.0
        )
        assert ready is not None, client.last_status
        deadline = time.monotonic() + 60.0
        while f"view: http://127.0.0.1:{web_port}" not in view_log.read_text():
            assert view.poll() is None and time.monotonic() < deadline, view_log.read_text()
            time.sleep(0.2)

        driver = browser()
        stack.callback(driver.quit)
        driver.get(f"http://127.0.0.1:{web_port}/")
        shown = wait_page(
            driver,
            lambda p: p["state"] == "idle" and f"obstacles {ready['obstacles']} (" in p["text"],
            PAGE_TIMEOUT,
            "the planner's idle state with the scene's obstacles",
        )
        assert client.last_status is not None and client.last_status["state"] == "idle"
        assert "planner: idle" in shown["text"]
        # software WebGL takes a while to compile and draw everything: look until it has
        deadline = time.monotonic() + PAGE_TIMEOUT
        while True:
            drawn, colours, obstacles = rendered(driver.get_screenshot_as_png())
            if (drawn > 0.02 and colours > 30 and obstacles > 0.002) or (
                time.monotonic() > deadline
            ):
                break
            time.sleep(1.0)
        assert drawn > 0.02 and colours > 30, (drawn, colours)
        assert obstacles > 0.002, obstacles  # the printer's spheres, in their source's colour
        with lock:
            start = robot.configuration(grasp[-1]).grasp_position

        # pick the printer's goal from the page's list, as a user clicks it
        picker = driver.execute_script(
            "return Array.from(document.querySelectorAll('input'))"
            f".find(i => i.value === {NO_SCENE!r} && i.offsetParent !== null)"
        )
        assert picker is not None, panel(driver)["text"]
        driver.execute_script("arguments[0].click()", picker)
        option = None
        deadline = time.monotonic() + 30.0
        while option is None and time.monotonic() < deadline:
            option = driver.execute_script(
                "return Array.from(document.querySelectorAll('[role=option]'))"
                ".find(o => o.textContent === 'printer')"
            )
        assert option is not None, "the scene list did not open"
        driver.execute_script("arguments[0].click()", option)

        deadline = time.monotonic() + 30.0
        while True:
            with lock:
                sent = [g for g in goals if g.id == "printer"]
            if sent:
                break
            assert time.monotonic() < deadline, "the page's goal never arrived on {ns}/goal"
            time.sleep(0.2)
        assert np.allclose(sent[0].position, printer.position, atol=1e-9)
        assert np.allclose(sent[0].quaternion, printer.quaternion, atol=1e-9)
        done = client.wait_for(
            lambda s: s.get("goal_id") == "printer" and s["state"] == "converged", 90.0
        )
        assert done is not None, client.last_status
        with lock:
            final = robot.configuration(grasp[-1]).grasp_position
        assert np.linalg.norm(final - np.array(printer.position)) < 0.02
        assert np.linalg.norm(start - np.array(printer.position)) > 0.1  # it moved there
        wait_page(
            driver,
            lambda p: p["state"] == "converged" and "goal printer" in p["text"],
            PAGE_TIMEOUT,
            "the convergence",
        )
        # the README's picture of the view (docs/view.md), without the software-GL notice
        driver.execute_script(
            "for (const n of document.querySelectorAll('[class*=Notification]')) n.remove()"
        )
        (tmp_path / "view.png").write_bytes(driver.get_screenshot_as_png())

        assert view.poll() is None, view_log.read_text()
        os.killpg(view.pid, signal.SIGINT)
        assert view.wait(timeout=20) == 0, view_log.read_text()
    assert "redrawing the view failed" not in view_log.read_text()
