"""Where the native step spends its time, by function: `perf` samples of the warm chunk loop.

    python benchmarks/native_profile.py [--scenario 1] [--seconds 2] [--pin 1] [--top 8]

Method: the full-size column of ``--scenario`` after 0.5 s of flow (as ``step_speed.py``, the
exact rule, fp32), then chunks of 1000 steps while ``perf record -e cpu-clock`` samples this
process for ``--seconds``. Prints each symbol's share of the samples (the native kernel's
``PairRows``, ``Rebuild``, ``Criterion``, ``Step`` and the rest) and the us/step of the sampled
chunks. Shares compare builds better than times on a machine whose speed drifts between
sittings. Needs Linux ``perf`` (``apt-get install linux-perf``). The last line printed is one JSON
object.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import tempfile
import time


def shares(report: str, top: int) -> dict[str, float]:
    """{symbol: percent} of the first ``top`` lines of ``perf report --sort symbol --stdio``."""
    out = {}
    for line in report.splitlines():
        m = re.match(r"^\s*([0-9.]+)%\s+\[[.k]\]\s+(.+?)\s*$", line)
        if m:  # the name ends at perf's padding; long template names are cut
            name = m.group(2).split("  ")[0]
            out[name if len(name) <= 80 else name[:77] + "..."] = float(m.group(1))
        if len(out) >= top:
            break
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=int, default=1)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--pin", type=int, default=None, metavar="CORE")
    ap.add_argument("--top", type=int, default=8)
    a = ap.parse_args(argv)
    if not a.seconds > 0:
        ap.error(f"--seconds must be > 0, got {a.seconds}")
    if shutil.which("perf") is None:
        ap.error("needs Linux perf on PATH (apt-get install linux-perf)")
    if a.pin is not None:
        os.sched_setaffinity(0, {a.pin})
    import jax
    from step_speed import prepared_runner

    runner, _, _ = prepared_runner(a.scenario, "float32", 1000, 0.5, 0)
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "perf.data")
        perf = subprocess.Popen(["perf", "record", "-q", "-e", "cpu-clock", "-p",
                                 str(os.getpid()), "-o", data, "--", "sleep", str(a.seconds)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        time.sleep(0.2)  # perf attaches
        steps, t0 = 0, time.perf_counter()
        while perf.poll() is None:
            runner.run_chunk()
            jax.block_until_ready(runner.state.position)
            steps += 1000
        wall = time.perf_counter() - t0
        if perf.returncode != 0:
            raise SystemExit(f"perf record failed: {perf.stderr.read().decode().strip()}")
        report = subprocess.run(["perf", "report", "-i", data, "--sort", "symbol", "--stdio"],
                                capture_output=True, text=True, check=True).stdout
    got = shares(report, a.top)
    for sym, pct in got.items():
        print(f"{pct:6.2f} %  {sym}")
    print(json.dumps({"scenario": a.scenario, "us_per_step": round(wall / steps * 1e6, 2),
                      "steps": steps, "shares_percent": got}))


if __name__ == "__main__":
    main()
