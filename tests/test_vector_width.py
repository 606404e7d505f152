"""Wide CPU vectors process-wide (`flowjax/_kernels/_backend.py`): `import flowjax` asks
XLA for 16 float32 lanes before JAX starts a backend, so that a user's own `jit` around a
flowjax call compiles with them too; a user's own choice, an opt-out and a backend that
started first are respected. Each case in a fresh interpreter, read off the debug options
XLA dumps with each program it compiles."""

import os
import pathlib
import subprocess
import sys

import pytest

SCRIPT = """
import sys
{before}
import jax, jax.numpy as jnp
{started}
import flowjax
from flowjax._kernels import _backend
f = flowjax.Source([0.0, 0.0, 0.0], 1.0)
jax.block_until_ready(jax.jit(lambda x: flowjax.sample(f, x))(jnp.ones((5, 3))))
if sys.argv[1] == "top":  # and at top level, where sample may ask for them per call
    jax.block_until_ready(flowjax.sample(f, jnp.ones((7, 3))))
print("process-wide", _backend._process_wide)
"""


def _run(tmp_path, env_flags="", opt_out=None, started=False, where="jit"):
    dump = tmp_path / "dump"
    env = dict(os.environ)
    # The flags of this process less the one flowjax set here on import.
    inherited = [f for f in env.get("XLA_FLAGS", "").split() if "prefer_vector_width" not in f]
    env["XLA_FLAGS"] = " ".join([*inherited, env_flags, f"--xla_dump_to={dump}"]).strip()
    env.pop("FLOWJAX_WIDE_VECTORS", None)
    if opt_out is not None:
        env["FLOWJAX_WIDE_VECTORS"] = opt_out
    code = SCRIPT.format(before="", started="jnp.ones(2) + 1" if started else "")
    done = subprocess.run(
        [sys.executable, "-c", code, where], env=env, capture_output=True, text=True, timeout=120
    )
    widths = set()
    for p in pathlib.Path(dump).glob("*.debug_options"):
        for line in p.read_text().splitlines():
            if line.startswith("xla_cpu_prefer_vector_width:"):
                widths.add(int(line.split(":")[1]))
    return done, widths


@pytest.mark.parametrize(
    "flags, opt_out, started, wide, in_jit, top",
    [
        # The user's jit gets 16 lanes, as does everything else.
        ("", None, False, True, {512}, {512}),
        # The user's own choice, everywhere.
        ("--xla_cpu_prefer_vector_width=128", None, False, False, {128}, {128}),
        # Opted out: XLA's default everywhere (a default is not dumped).
        ("", "0", False, False, set(), set()),
        # A backend started before flowjax: too late for the flag; `sample` asks per call.
        ("", None, True, False, set(), {512}),
    ],
    ids=["default", "user-flag", "opt-out", "backend-first"],
)
def test_wide_vectors_reach_a_users_jit(tmp_path, flags, opt_out, started, wide, in_jit, top):
    for where, want in (("jit", in_jit), ("top", top)):
        done, widths = _run(tmp_path / where, flags, opt_out, started, where)
        assert done.returncode == 0, done.stderr
        assert f"process-wide {wide}" in done.stdout
        assert widths == want, where


def test_bad_opt_out_names_the_variable(tmp_path):
    done, _ = _run(tmp_path, opt_out="maybe")
    assert done.returncode != 0
    assert "FLOWJAX_WIDE_VECTORS must be 1 or 0, got 'maybe'" in done.stderr
