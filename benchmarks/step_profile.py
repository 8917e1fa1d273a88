"""Where a compiled step spends its time, by source line: a profiler trace of one chunk.

    python benchmarks/step_profile.py [--steps 1000] [--top 30] [--scenario 1] [--pin CORE]

Method: the full-size column of ``--scenario`` after 0.5 s of flow (as ``step_speed.py``), one
chunk of ``--steps`` steps of the engine that ``snowjax run`` uses, traced with
``jax.profiler``. Each XLA thunk in the trace is mapped to the innermost ``snowjax`` source line
of its HLO instruction (the compiled module's stack frames). Conditionals and loops are left
out, because their time is that of the thunks inside them. The profiler adds about 1 us per thunk,
so small kernels look dearer than they are: use it to find where the time goes, and
``step_speed.py --pin`` to time a change. The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import os
import re
import tempfile


def stack_frames(hlo: str) -> dict[str, str]:
    """{instruction name: 'file.py:line function'} of the innermost snowjax frame."""
    tables = {"FileNames": {}, "FunctionNames": {}, "FileLocations": {}, "StackFrames": {}}
    section = None
    for line in hlo.splitlines():
        if line in tables:
            section = line
            continue
        m = re.match(r"^(\d+) (.*)$", line)
        if section and m:
            tables[section][int(m.group(1))] = m.group(2)
        elif section:
            section = None
    files = {k: v.strip('"') for k, v in tables["FileNames"].items()}
    funcs = {k: v.strip('"') for k, v in tables["FunctionNames"].items()}

    def fields(text):
        return {k: int(v) for k, v in re.findall(r"(\w+)=(\d+)", text)}

    locs = {k: fields(v) for k, v in tables["FileLocations"].items()}
    frames = {k: fields(v) for k, v in tables["StackFrames"].items()}

    def innermost(fid):
        seen = set()
        while fid in frames and fid not in seen:
            seen.add(fid)
            loc = locs[frames[fid]["file_location_id"]]
            path = files[loc["file_name_id"]]
            if "/snowjax/" in path:
                return f"{os.path.basename(path)}:{loc['line']} {funcs[loc['function_name_id']]}"
            fid = frames[fid]["parent_frame_id"]
        return "(outside snowjax)"

    out = {}
    for line in hlo.splitlines():
        m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = .*stack_frame_id=(\d+)", line)
        if m:
            out[m.group(1)] = innermost(int(m.group(2)))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--scenario", type=int, default=1)
    ap.add_argument("--pin", type=int, default=None, metavar="CORE")
    a = ap.parse_args(argv)
    if a.pin is not None:
        os.sched_setaffinity(0, {a.pin})
    import jax
    import jax.profiler
    from step_speed import prepared_runner

    runner, _, _ = prepared_runner(a.scenario, "float32", a.steps, 0.5, 0)
    batched = jax.tree_util.tree_map(lambda x: x[None], runner.state)
    chunk = runner.engine._chunk_fn(a.steps, 1, guard=False)  # what run_chunk runs when clean
    hlo = chunk.lower(batched, runner.schedule).compile().as_text()
    where = stack_frames(hlo)
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp, create_perfetto_trace=True)
        runner.run_chunk()
        jax.block_until_ready(runner.state.position)
        jax.profiler.stop_trace()
        trace = glob.glob(os.path.join(tmp, "**", "*.trace.json.gz"), recursive=True)
        events = json.load(gzip.open(max(trace, key=os.path.getmtime)))["traceEvents"]
    per_line = collections.defaultdict(lambda: [0, 0.0])
    for e in events:
        name = e.get("name", "")
        if e.get("ph") != "X" or name not in where or name.startswith(("cond", "while")):
            continue
        per_line[where[name]][0] += 1
        per_line[where[name]][1] += e["dur"]
    rows = sorted(per_line.items(), key=lambda kv: -kv[1][1])
    for src, (count, us) in rows[:a.top]:
        print(f"{us / a.steps:8.2f} us/step {count / a.steps:6.1f} thunks/step  {src}")
    total = sum(us for _, us in per_line.values()) / a.steps
    thunks = sum(c for c, _ in per_line.values()) / a.steps
    print(json.dumps({"profiled_us_per_step": round(total, 1), "thunks_per_step": round(thunks, 1),
                      "steps": a.steps, "scenario": a.scenario, "pinned_core": a.pin,
                      "top": {src: round(us / a.steps, 2) for src, (_, us) in rows[:a.top]}}))


if __name__ == "__main__":
    main()
