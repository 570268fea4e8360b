"""What the surgeon waits for at the console: the button pressed → the new capture drawn on the live page.

    python benchmarks/live_view.py [--case CASE] [--repeat 8] [--gpu]

``ralpmr serve`` on a copy of the case (the served capture path, as the button runs it) and the
viewer's live page ``/cases/<case>/live`` open in Debian's Chromium (headless; SwiftShader unless
``--gpu``).  Each round presses the button (``ralpmr capture --via-server``); the page notices the
new capture (its ``latest`` request, waiting on the server) and opens it in place.

Printed, median and p95 over the rounds: the button (client wall time: press → capture on disk);
on disk → the page noticed it; noticed → the new capture's first frame (and its parts); press →
first frame, what the surgeon waits for, and its ratio to the button alone.  The baseline, each
round in the same browser: the new capture's page loaded (what opening it by hand, or a reload,
costs) → its first frame, and the ratio of the open in place to it.  The page's
open is software GL here: a console's GPU browser opens it faster, the ratio is the point.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))
sys.path.insert(0, str(REPO))

from end_to_end import _p95, _run_cli, _start_serve, _stop_serve  # noqa: E402
from viewer import serve as serve_viewer  # noqa: E402

READY = "window.ralpmrViewer && window.ralpmrViewer.ready"


def _rounds(page, case: Path, api: str, env: dict, repeat: int) -> list[dict]:
    left, right = case / "intraop" / "left.png", case / "intraop" / "right.png"
    button = ["capture", str(case), "--left", str(left), "--right", str(right), "--via-server", "--api-url", api]
    out = []
    for i in range(repeat + 1):  # the first is the served path's first request: left out
        shown = page.evaluate("(window.ralpmrViewer.followed || {}).id || null")
        t_press = time.time()
        wall, _ = _run_cli(button, env)
        on_disk = (case / "captures").stat().st_mtime_ns / 1e9  # the new folder's rename into captures/
        page.wait_for_function(
            f"(window.ralpmrViewer.followed || {{}}).drawnEpochMs && window.ralpmrViewer.followed.id !== "
            f"{json.dumps(shown)}",
            timeout=120_000,
            polling=50,
        )
        followed, swap = page.evaluate("[window.ralpmrViewer.followed, window.ralpmrViewer.swapMs]")
        noticed, drawn = followed["noticedEpochMs"] / 1000, followed["drawnEpochMs"] / 1000
        # the baseline: the same capture's page loaded (what opening it by hand, or a reload, costs)
        t_load = time.perf_counter()
        page.goto(page.url)
        page.wait_for_function(READY, timeout=120_000)
        loaded = time.perf_counter() - t_load
        if i:
            parts = {f"  {k}": v / 1000 for k, v in swap.items()}
            out.append(
                {
                    "button": wall,
                    "noticed": noticed - on_disk,
                    "opened": drawn - noticed,
                    **parts,
                    "total": drawn - t_press,
                    "page": loaded,
                }
            )
        time.sleep(0.5)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", type=Path, default=None, help="a case with pre-op (default: the demo phantom)")
    ap.add_argument("--repeat", type=int, default=8, help="button presses measured (after one first press)")
    ap.add_argument("--gpu", action="store_true", help="the machine's GPU instead of SwiftShader")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    from ralpmr.cli.demo import ensure_demo_case
    from ralpmr.orchestration import free_port, server_env
    from ralpmr.pipeline.capture import run_capture
    from ralpmr.pipeline.preop import run_preop

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        cases = tmp / "cases"
        case = cases / (args.case.name if args.case else "demo")
        if args.case:
            shutil.copytree(args.case, case, ignore=shutil.ignore_patterns("captures"))
        else:
            ensure_demo_case(case)
        if not (case / "preop" / "preop.json").is_file():
            run_preop(case)
        run_capture(case, case / "intraop" / "left.png", case / "intraop" / "right.png")  # the page opens on one
        port = free_port()
        api = f"http://127.0.0.1:{port}/api"
        env = server_env(api_url=api, home=tmp / "prefect")
        proc, _ = _start_serve(tmp, cases, env, port)
        viewer_url, viewer = serve_viewer(cases, tmp)
        gl = [] if args.gpu else ["--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=gl)
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(f"{viewer_url}/cases/{case.name}/live")
                page.wait_for_function(READY, timeout=120_000)
                rounds = _rounds(page, case, api, env, args.repeat)
                browser.close()
        finally:
            viewer.should_exit = True
            _stop_serve(proc)
    print(
        f"live page on {case.name}: {len(rounds)} button presses (after a first), Chromium "
        f"{'GPU' if args.gpu else 'SwiftShader'}, 1280x800"
    )
    print(f"{'':<44}{'median s':>10}{'p95 s':>8}")
    for key, name in (
        ("button", "button (press → capture on disk)"),
        ("noticed", "on disk → the live page noticed it"),
        ("opened", "noticed → new capture's first frame"),
        *((k, f"{k} (opened in place)") for k in rounds[0] if k.startswith("  ")),
        ("total", "press → first frame (the wait)"),
        ("page", "baseline: its page loaded → first frame"),
    ):
        v = [r[key] for r in rounds]
        print(f"{name:<44}{statistics.median(v):>10.3f}{_p95(v):>8.3f}")
    ratio = statistics.median(r["total"] / r["button"] for r in rounds)
    print(f"press → drawn / button alone: {ratio:.2f}x (median of the rounds' ratios)")
    ratio = statistics.median(r["opened"] / r["page"] for r in rounds)
    print(f"opened in place / its page loaded: {ratio:.2f}x (median of the rounds' ratios)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
