"""Capture → scene.glb on disk: seconds per stage, beside a bare OpenCV SGBM on the same pair.

    python benchmarks/end_to_end.py [--case cases/demo] [--repeat 3]
    python benchmarks/end_to_end.py --via-server [--repeat 10]

``--via-server`` starts a real Prefect server and ``ralpmr serve`` (temporary ``PREFECT_HOME``, a
free loopback port) on a copy of the case, times the first ``ralpmr capture --via-server`` after
the server is up and then ``--repeat`` more (button → scene + overlay on disk, as the surgeon
waits: a fresh ``ralpmr`` process each time, exactly the console command), and prints their
median and p95 beside, in the same run and on the same case: the cold ``ralpmr capture`` CLI's
wall time, the in-process pipeline (``run_capture``) and the bare OpenCV SGBM.

Generates the demo phantom case if it is missing, fits pre-op once, then times
``ralpmr.pipeline.capture.run_capture`` (in-process, so Python start-up is not counted) and, in the same
run, the plain OpenCV baseline: rectify + full-resolution SGBM over 320 disparities + reproject.
Target (issue 6): scene and overlay on disk ≤ 1.5 s; the paper: under a minute.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

from ralpmr.cli.demo import ensure_demo_case  # noqa: E402
from ralpmr.io.calibration import load_calibration, stereo_rectify  # noqa: E402
from ralpmr.pipeline.capture import run_capture  # noqa: E402
from ralpmr.pipeline.preop import run_preop  # noqa: E402
from ralpmr.preop_cache import PreopCache  # noqa: E402


def opencv_baseline(left_path: Path, right_path: Path, calib) -> float:
    """Rectify + full-resolution SGBM over 320 disparities (−160..160) + reproject; seconds."""
    t0 = time.perf_counter()
    left = cv2.imread(str(left_path), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(right_path), cv2.IMREAD_GRAYSCALE)
    R1, R2, P1, P2, Q, *_ = stereo_rectify(calib)
    size = calib.image_size
    m1 = cv2.initUndistortRectifyMap(calib.left.K, calib.left.dist, R1, P1, size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(calib.right.K, calib.right.dist, R2, P2, size, cv2.CV_32FC1)
    lr = cv2.remap(left, *m1, cv2.INTER_LINEAR)
    rr = cv2.remap(right, *m2, cv2.INTER_LINEAR)
    sgbm = cv2.StereoSGBM_create(minDisparity=-160, numDisparities=320, blockSize=5, P1=8 * 25, P2=32 * 25,
                                 uniquenessRatio=5, mode=cv2.STEREO_SGBM_MODE_SGBM)
    disp = sgbm.compute(lr, rr).astype(np.float32) / 16.0
    pts = cv2.reprojectImageTo3D(disp, Q)
    _ = pts[disp > -160]
    return time.perf_counter() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", type=Path, default=None, help="a phantom case (default: a fresh one in a temp folder)")
    ap.add_argument("--repeat", type=int, default=None, help="runs (default 3; 10 with --via-server)")
    ap.add_argument("--via-server", action="store_true", help="time served captures through `ralpmr serve`")
    args = ap.parse_args()
    if args.via_server:
        return via_server(args.case, args.repeat or 10)
    args.repeat = args.repeat or 3
    with tempfile.TemporaryDirectory() as tmp:
        case = args.case or Path(tmp) / "demo"
        ensure_demo_case(case)
        run_preop(case)
        calib = load_calibration(case / "calibration.json")
        left, right = case / "intraop" / "left.png", case / "intraop" / "right.png"
        opencv_baseline(left, right, calib)  # warm-up (OpenCV's thread pool, page cache)
        cache = PreopCache()  # what `ralpmr serve` passes: the pre-op in memory
        cache.get(case / "preop")
        loaders = {"cold": None, "warm": cache.get}  # cold: the compact bundle read per capture (the CLI)
        stages: dict[str, list] = {k: [] for k in loaders}
        base, status, res = [], None, None
        for i in range(args.repeat):
            base.append(opencv_baseline(left, right, calib))
            for name, loader in loaders.items():
                res = run_capture(case, left, right, capture_id=f"bench-{time.time_ns()}", preop_loader=loader)
                stages[name].append(res.timings_s)
                status = res.registration.status
                if i < args.repeat - 1 or name != "warm":
                    shutil.rmtree(res.folder)  # keep the last run's outputs only
        _print_stages(stages, statistics.median(base), case, calib, args.repeat, status)
        if args.case and res is not None:
            print(f"last run's outputs: {res.folder}")
    return 0


def _print_stages(stages: dict, sgbm: float, case: Path, calib, repeat: int, status) -> None:
    """Median seconds per stage, pre-op cold (bundle read) and warm (in memory), beside the bare SGBM.

    Stages overlap (pre-op and segment run beside reconstruct; overlay, scene and the scoring
    beside each other), so they do not add up: ``after register`` is the wall time from the
    registration's end to the capture folder's rename (scene + overlay + write).
    """
    print(f"end-to-end capture on {case.name} ({calib.image_size[0]}x{calib.image_size[1]}), {repeat} runs, "
          f"registration {status}")
    print(f"{'stage':<16}" + "".join(f"{k + ' s':>10}" for k in stages))
    for s in stages.values():
        for t in s:
            t["after register"] = t["total"] - t["load"] - t["reconstruct"] - t["register"]
            t["without register"] = t["total"] - t["register"]
    keys = [k for k in stages["cold"][0] if k != "total"] + ["total"]
    for k in keys:
        print(f"{k:<16}" + "".join(f"{statistics.median(t[k] for t in s):>10.3f}" for s in stages.values()))
    for name, s in stages.items():
        t = statistics.median(x["total"] for x in s)
        print(f"{name}: total {t:.3f} s = {t / sgbm:.2f} x the bare SGBM")
    print(f"{'opencv SGBM':<16}{sgbm:>10.3f}   (rectify + full-res SGBM over 320 disparities + reproject, same run)")


def _p95(values) -> float:
    return float(np.percentile(np.asarray(values, float), 95))


def _run_cli(argv: list[str], env: dict) -> tuple[float, str]:
    """Wall time and stdout of one ``ralpmr`` process (exit 0, or 3: registration failed, outputs written)."""
    import subprocess

    t0 = time.perf_counter()
    r = subprocess.run([str(Path(sys.executable).with_name("ralpmr")), *argv], env=env, capture_output=True,
                       text=True, stdin=subprocess.DEVNULL)
    dt = time.perf_counter() - t0
    if r.returncode not in (0, 3):  # 3: the registration failed, but scene + overlay (with its banner) are written
        raise SystemExit(f"`ralpmr {' '.join(argv)}` exited {r.returncode}: {r.stderr.strip()[-500:]}")
    return dt, r.stdout


def _served_parts(stdout: str) -> dict:
    """The client's ``served parts (s): {...}`` line (``capture --via-server -v``)."""
    import json

    for line in stdout.splitlines():
        if "served parts (s): " in line:
            return json.loads(line.split("served parts (s): ", 1)[1])
    return {}


def _start_serve(tmp: Path, cases: Path, env: dict, port: int):
    """``ralpmr serve`` in its own process group; returns (process, seconds until it printed its UI line)."""
    import subprocess

    t0 = time.perf_counter()
    with open(tmp / "serve.log", "wb") as log:  # the child keeps its own handle
        proc = subprocess.Popen([str(Path(sys.executable).with_name("ralpmr")), "serve", "--cases", str(cases),
                                 "--port", str(port)], env=env, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        while "Prefect UI" not in (tmp / "serve.log").read_text(errors="replace"):  # printed once ready
            if proc.poll() is not None or time.perf_counter() - t0 > 300:
                raise SystemExit(f"ralpmr serve did not start: {(tmp / 'serve.log').read_text()[-2000:]}")
            time.sleep(0.1)
    except BaseException:  # Ctrl-C or a failed start: never leave the server running
        _stop_serve(proc)
        raise
    return proc, time.perf_counter() - t0


def _stop_serve(proc) -> None:
    import os
    import signal
    import subprocess

    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)


def _completion_tails(api: str, regs: list[dict]) -> list[float]:
    """Seconds from each served capture on disk to its flow run COMPLETED (artifacts published)."""
    from datetime import datetime

    from ralpmr.orchestration import wait_for_flow_run

    tails = []
    for reg in regs:
        run_id = reg["served"]["flow_run_id"]
        fr = wait_for_flow_run(api, run_id, timeout_s=120)
        created, ended = (datetime.fromisoformat(fr[k].replace("Z", "+00:00")).timestamp()
                          for k in ("created", "end_time"))
        tails.append(ended - created - reg["served"]["round_trip_s"])
    return tails


def _served_rounds(case: Path, api: str, env: dict, calib, repeat: int) -> dict:
    """First + *repeat* warm served captures (each paired with a bare SGBM just before it), then CLI and in-process."""
    import json

    left, right = case / "intraop" / "left.png", case / "intraop" / "right.png"
    served = ["capture", str(case), "--left", str(left), "--right", str(right), "--via-server", "--api-url", api, "-v"]
    # every measurement is paired with a bare SGBM just before it: this machine's load drifts
    opencv_baseline(left, right, calib)  # warm-up (OpenCV's thread pool, page cache)
    m: dict = {"base_first": opencv_baseline(left, right, calib)}
    m["first"], _ = _run_cli(served, env)
    m["warm"], m["base"], m["parts"] = [], [], []
    for _ in range(repeat):
        m["base"].append(opencv_baseline(left, right, calib))
        dt, out = _run_cli(served, env)
        m["warm"].append(dt)
        m["parts"].append(_served_parts(out))
    regs = [json.loads(p.read_text()) for p in sorted(case.glob("captures/*/registration.json"))]
    regs = [r for r in regs if "served" in r]
    m["statuses"] = [r.get("status") for r in regs]
    m["served_stages"] = [r["timings_s"] for r in regs][1:]
    m["tails"] = _completion_tails(api, regs[1:])
    m["cli"], m["base_cli"] = [], []
    for _ in range(3):
        m["base_cli"].append(opencv_baseline(left, right, calib))
        m["cli"].append(_run_cli(["capture", str(case), "--left", str(left), "--right", str(right)], env)[0])
    m["inproc"], m["base_inproc"] = [], []
    for _ in range(3):
        m["base_inproc"].append(opencv_baseline(left, right, calib))
        t0 = time.perf_counter()
        run_capture(case, left, right, capture_id=f"bench-{time.time_ns()}")
        m["inproc"].append(time.perf_counter() - t0)
    return m


def _print_served(case: Path, calib, repeat: int, ready_s: float, m: dict) -> None:
    from ralpmr.served_capture import PARTS

    all_base = m["base"] + m["base_cli"] + m["base_inproc"] + [m["base_first"]]

    def ratio(values, bases):
        return statistics.median(v / bb for v, bb in zip(values, bases))

    print(f"served capture on {case.name} ({calib.image_size[0]}x{calib.image_size[1]}), 1 first + {repeat} warm "
          f"requests, `ralpmr capture --via-server` wall time (button → scene + overlay on disk)")
    print(f"{'':<38}{'median s':>10}{'p95 s':>8}{'/ SGBM':>8}   (ratio: to the SGBM run just before each)")
    parts = m["parts"]
    accounted = [sum(p.values()) for p in parts]
    rows = [("serve start → ready (once)", [ready_s], [statistics.median(all_base)]),
            ("served, first request", [m["first"]], [m["base_first"]]),
            ("served, warm", m["warm"], m["base"])]
    rows += [(f"  {name} (client's parts)", [p.get(f"{name}_s", float("nan")) for p in parts], m["base"])
             for name, _, _ in PARTS]
    rows += [("  unaccounted (process exit, clocks)", [w - a for w, a in zip(m["warm"], accounted)], m["base"]),
             ("after the answer: on disk → COMPLETED", m["tails"], m["base"]),
             ("CLI `ralpmr capture` (cold)", m["cli"], m["base_cli"]),
             ("in-process run_capture", m["inproc"], m["base_inproc"]),
             ("bare OpenCV SGBM", all_base, None)]
    for name, v, bases in rows:
        if v:
            r = ratio(v, bases) if bases else 1.0
            print(f"{name:<38}{statistics.median(v):>10.3f}{_p95(v):>8.3f}{r:>8.2f}")
    overhead = [w - s["total"] for w, s in zip(m["warm"], m["served_stages"])]
    print(f"served round trip minus its pipeline: median {statistics.median(overhead):.3f} s, "
          f"p95 {_p95(overhead):.3f} s")
    stages = m["served_stages"]
    print("served pipeline stages (median of the warm requests, s): "
          + ", ".join(f"{k} {statistics.median(s[k] for s in stages):.3f}" for k in stages[0]))
    print(f"registration status of the served captures: {m['statuses'].count('ok')} ok of {len(m['statuses'])}")
    print("targets: warm median ≤ 2.5 s, p95 ≤ 4 s; first request ≤ 6 s; in-process pipeline ≤ 0.5 s")


def via_server(case_arg: Path | None, repeat: int) -> int:
    """Served round trips (first and warm, part by part) beside CLI wall time, in-process pipeline and bare SGBM."""
    from ralpmr.orchestration import free_port, server_env

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        cases = tmp / "cases"
        case = cases / (case_arg.name if case_arg else "demo")  # named as given: the header says which case
        if case_arg:
            shutil.copytree(case_arg, case, ignore=shutil.ignore_patterns("captures"))
        else:
            ensure_demo_case(case)
        if not (case / "preop" / "preop.json").is_file():
            run_preop(case)
        calib = load_calibration(case / "calibration.json")
        port = free_port()
        api = f"http://127.0.0.1:{port}/api"
        env = server_env(api_url=api, home=tmp / "prefect")
        proc, ready_s = _start_serve(tmp, cases, env, port)
        try:
            m = _served_rounds(case, api, env, calib, repeat)
        finally:
            _stop_serve(proc)
        _print_served(case, calib, repeat, ready_s, m)
    return 0


if __name__ == "__main__":
    sys.exit(main())
