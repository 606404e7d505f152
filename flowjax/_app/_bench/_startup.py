"""How soon the command line answers, in new processes: `flowjax check`, the first step
of `flowjax fit` and `flowjax edit` ready to serve, each with an empty compilation cache
(cold) and again with the cache the cold run filled (warm).

The scene is the demo's (`hose`). Every figure is the wall time of a fresh
`python -m flowjax` process, as a user waits for it; the fit's first step is also given
on the fit's own clock (from the scene loaded to the first step done, what the progress
bar shows). The baseline is `python -c "import jax"` in the same run: no flowjax command
can start sooner.

The processes run with their compiled bytecode written to (and read from) a temporary
folder, filled by one `import flowjax` first: what an installed flowjax has (`pip
install` compiles it). Without it, a process with `PYTHONDONTWRITEBYTECODE` set (or a
source tree it cannot write) compiles flowjax's 70 modules from source every time, about
0.2 s.
"""

import json
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ._common import row

SUITE = "startup"
GOALS = {"check": 1.5, "fit cold": 5.0, "fit warm": 1.0, "edit cold": 10.0, "edit warm": 3.0}


def _wall(cmd: list[str], env: dict, cwd: Path) -> tuple[float, subprocess.CompletedProcess]:
    start = time.perf_counter()
    done = subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=600)
    return time.perf_counter() - start, done


def _fit(scene: str, out: Path, env: dict, cwd: Path) -> tuple[float, float]:
    cmd = [sys.executable, "-m", "flowjax", "fit", scene, "--out", str(out), "--force"]
    seconds, done = _wall([*cmd, "--no-plots", "--max-steps", "1"], env, cwd)
    if done.returncode not in (0, 3):
        raise RuntimeError(f"flowjax fit failed: {done.stderr.strip()[-400:]}")
    report = json.loads((out / "report.json").read_text())
    return seconds, float(report["wall_seconds"])


def _edit_ready(scene: str, env: dict, cwd: Path) -> float:
    cmd = [sys.executable, "-m", "flowjax", "edit", scene, "--port", "0"]
    start = time.perf_counter()
    with (
        subprocess.Popen(
            cmd, env=env, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        ) as proc,
        selectors.DefaultSelector() as sel,
    ):
        try:
            sel.register(proc.stdout, selectors.EVENT_READ)
            lines = []
            while time.perf_counter() - start < 300:
                if not sel.select(timeout=1.0):
                    if proc.poll() is not None:
                        break
                    continue
                line = proc.stdout.readline()
                if not line:
                    break
                lines.append(line)
                if "http://" in line:
                    return time.perf_counter() - start
            raise RuntimeError(f"flowjax edit never served: {''.join(lines)[-400:]}")
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()


def run(*, quick: bool = False) -> list[dict]:
    import flowjax

    del quick  # each figure is one process already
    scene = str(flowjax.example_scene("hose"))
    cwd = Path(scene).parent
    rows = []
    with tempfile.TemporaryDirectory(prefix="flowjax-bench-startup-") as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, FLOWJAX_CACHE_DIR=str(tmp / "cache"))
        env.pop("PYTHONDONTWRITEBYTECODE", None)
        env["PYTHONPYCACHEPREFIX"] = str(tmp / "bytecode")
        _wall([sys.executable, "-c", "import flowjax"], env, cwd)  # as `pip install` does
        base, _ = _wall([sys.executable, "-c", "import jax"], env, cwd)
        baseline = dict(baseline="python -c 'import jax'", baseline_value=base)

        def add(name, key, value, note=""):
            rows.append(
                row(
                    SUITE,
                    name,
                    value,
                    "s",
                    **baseline,
                    ratio=base / value,
                    goal=f"<= {GOALS[key]:g} s",
                    met=value <= GOALS[key],
                    notes=note,
                )
            )

        fit_cold, fit_cold_clock = _fit(scene, tmp / "cold", env, cwd)
        edit_cold = _edit_ready(scene, env, cwd)
        fit_warm, fit_warm_clock = _fit(scene, tmp / "warm", env, cwd)
        edit_warm = _edit_ready(scene, env, cwd)
        check, done = _wall([sys.executable, "-m", "flowjax", "check", scene], env, cwd)
        if done.returncode != 0:
            raise RuntimeError(f"flowjax check failed: {done.stdout.strip()[-400:]}")
        add("flowjax check, demo scene", "check", check)
        add(
            "first fit step, cold cache (fit's clock)",
            "fit cold",
            fit_cold_clock,
            f"the command to its first step {fit_cold:.1f} s",
        )
        add(
            "first fit step, warm cache (fit's clock)",
            "fit warm",
            fit_warm_clock,
            f"the command to its first step {fit_warm:.1f} s",
        )
        add("flowjax edit ready, cold cache", "edit cold", edit_cold)
        add("flowjax edit ready, warm cache", "edit warm", edit_warm)
    return rows
