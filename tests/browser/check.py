"""Drives the console and the report in headless Chromium (Debian's, with Playwright).

    check.py console URL TRACE SHOTS   the console of a running candy job: the stage advances,
                                       pause stops the robot (the trace says so), resume,
                                       done hands gummies over, the run completes
    check.py fleet URL ENGINES SHOTS   the fleet page of the console at URL: one row per engine
                                       of ENGINES (`lab/r1=CONSOLE_URL,...`), linking to it
    check.py report FILE SHOTS         a report: its content, and no network request

Exits non-zero with the reason on the first check that fails; screenshots go to SHOTS.
"""

import json
import os
import re
import sys
import time

from playwright.sync_api import expect, sync_playwright

CHROMIUM = os.environ.get("CHROMIUM", "/usr/bin/chromium")
# As root, in a sandbox without a network: no sandbox, no background connections.
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def events(trace):
    with open(trace) as f:
        return [json.loads(line) for line in f if line.strip()]


def wait_trace(trace, what, pred, secs=30):
    deadline = time.time() + secs
    while time.time() < deadline:
        if any(pred(e) for e in events(trace)):
            return
        time.sleep(0.05)
    sys.exit(f"the trace never showed {what}")


def stage(page, sid):
    return page.locator(f'#stages li[data-stage="{sid}"]')


def console(url, trace, shots):
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 860})
        page.goto(url)
        expect(page.locator("#conn")).to_have_text("live", timeout=20_000)
        expect(stage(page, "gummies")).to_have_attribute("data-state", "running", timeout=20_000)
        # What an operator looks for first: the running stage's prompt, stage i of N, the
        # attempt, the latest p beside the threshold (as the trace has them), the time.
        now = page.locator('#now .now[data-lane=""]')
        started = next(e for e in events(trace) if e.get("event") == "stage_started")
        expect(now.locator(".prompt")).to_have_text(started["prompt"])
        expect(now.locator(".pos")).to_have_text(f"1 of {started['of']}")
        expect(now.locator(".attempt")).to_have_text("1")
        wait_trace(trace, "an inference", lambda e: e.get("event") == "inference")
        expect(now.locator(".p")).to_have_text(re.compile(r"^\d\.\d{3} / 0\.20$"), timeout=10_000)
        shown = float(now.locator(".p").inner_text().split(" / ")[0])
        asked = [e["p"] for e in events(trace) if e.get("event") == "inference" and e["stage"] == "gummies"]
        assert any(abs(shown - p) < 5e-4 for p in asked), (shown, asked)
        t1 = float(page.locator("#elapsed").inner_text().removesuffix(" s"))
        time.sleep(0.6)
        t2 = float(page.locator("#elapsed").inner_text().removesuffix(" s"))
        assert t2 > t1, ("the elapsed time does not run", t1, t2)
        # A run on no zenoh network has no fleet page to link to.
        expect(page.locator("#fleet-link")).to_be_hidden()
        page.click('button[data-action="pause"]')
        expect(page.locator("#ack")).to_have_text("pause: paused (gummies)")
        expect(stage(page, "gummies")).to_have_attribute("data-state", "paused")
        # The robot stopped: the trace has the request from the console, then the stop.
        wait_trace(trace, "the pause", lambda e: e.get("event") == "stop" and e.get("reason") == "pause")
        ev = events(trace)
        k = next(i for i, e in enumerate(ev) if e.get("event") == "operator" and e["action"] == "pause")
        assert ev[k]["origin"].startswith("console 127.0.0.1:"), ev[k]
        assert ev[k + 1]["event"] == "stop" and ev[k + 1]["reason"] == "pause", ev[k + 1]
        # Paused: nothing is asked or executed.
        time.sleep(1.0)
        later = events(trace)[k + 2 :]
        assert not any(e["event"] in ("inference", "actions") for e in later), later
        expect(page.locator('#charts svg[data-lane=""] polyline')).to_have_count(1)
        expect(page.locator("#images img").first).to_be_visible(timeout=5_000)
        page.screenshot(path=os.path.join(shots, "console.png"))
        page.click('button[data-action="resume"]')
        expect(page.locator("#ack")).to_have_text("resume: running (gummies)")
        page.click('button[data-action="done"]')
        expect(page.locator("#ack")).to_have_text("done: homing (gummies)")
        # Handed over: gummies is done by the operator, and the run goes on to the end.
        expect(stage(page, "gummies").locator(".st")).to_have_text("operator", timeout=10_000)
        expect(stage(page, "kinder#1")).not_to_have_attribute("data-state", "waiting", timeout=10_000)
        expect(page.locator("#outcome")).to_have_attribute("data-outcome", "success", timeout=90_000)
        expect(page.locator("#log li")).to_have_count(3)
        page.screenshot(path=os.path.join(shots, "console-finished.png"))
        browser.close()


def fleet(url, engines, shots):
    """The fleet page of one engine's console: a row per engine, each linking to its console."""
    want = dict(e.split("=", 1) for e in engines.split(","))
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1300, "height": 600})
        page.goto(url + "fleet")
        rows = page.locator("#rows tr")
        expect(rows).to_have_count(len(want), timeout=20_000)
        for prefix, console_url in want.items():
            row = page.locator(f'#rows tr[data-engine="{prefix}"]')
            expect(row).to_have_count(1)
            expect(row.locator("td").nth(1)).to_have_text("candy")
            expect(row.locator("td").nth(2)).to_contain_text(" of 6", timeout=10_000)
            expect(row.locator("a")).to_have_attribute("href", console_url)
        page.screenshot(path=os.path.join(shots, "fleet.png"))
        # The run page links to it.
        page.goto(url)
        expect(page.locator("#fleet-link")).to_be_visible(timeout=10_000)
        browser.close()


def report(path, shots):
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        page = browser.new_page(viewport={"width": 1300, "height": 1000})
        remote = []
        page.on("request", lambda r: remote.append(r.url) if not r.url.startswith("file:") else None)
        page.goto("file://" + os.path.abspath(path))
        expect(page.locator("#outcome")).to_contain_text("success")
        expect(page.locator("#outcome")).to_contain_text("6 of 6 stages completed")
        expect(page.locator('#timeline .bar[data-stage="gummies"]')).to_have_count(1)
        expect(page.locator("#timeline .pause")).to_have_count(1)
        expect(page.locator("#plot svg")).to_be_visible()
        expect(page.locator('#stages tr[data-stage="gummies"] td').nth(5)).to_have_text("operator")
        expect(page.locator("#transitions")).to_contain_text("lollipop")
        ops = page.locator("#operator")
        expect(ops).to_contain_text("pause")
        expect(ops).to_contain_text("resume")
        expect(ops).to_contain_text("done")
        page.screenshot(path=os.path.join(shots, "report.png"), full_page=True)
        browser.close()
        if remote:
            sys.exit(f"the report loaded from the network: {remote}")


if __name__ == "__main__":
    mode = sys.argv[1]
    if mode == "console":
        console(sys.argv[2], sys.argv[3], sys.argv[4])
    elif mode == "fleet":
        fleet(sys.argv[2], sys.argv[3], sys.argv[4])
    elif mode == "report":
        report(sys.argv[2], sys.argv[3])
    else:
        sys.exit(f"unknown mode {mode}")
    print(f"check.py {mode}: ok")
