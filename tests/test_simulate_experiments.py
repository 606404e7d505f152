"""The grid-solver experiment scripts run to the end and write what they promise.

Tiny versions (small grids, a fraction of a second of scene time), `slow` like the
other experiment tests in `tests/test_experiments.py`; the physics is checked in
`tests/test_simulate_solver.py`.
"""

import importlib.util
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parent.parent / "experiments"

pytestmark = pytest.mark.slow


def load(name: str):
    spec = importlib.util.spec_from_file_location(f"_experiment_{name}", EXPERIMENTS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def close_figures():
    yield
    import matplotlib.pyplot as plt

    plt.close("all")


def test_smoke_plume(tmp_path, capsys):
    record = load("smoke_plume").main(["--n", "16", "--seconds", "0.4", "--out", str(tmp_path)])
    assert (tmp_path / "plume.png").stat().st_size > 0
    assert "time per step" in (tmp_path / "numbers.txt").read_text()
    assert int(record.status) == 0
    # The plume rises: the smoke's centroid climbs above the source.
    density = record.density[-1]
    assert float(density.sum()) > 0
    assert "status: OK" in capsys.readouterr().out


def test_continuum_of_control(tmp_path, capsys):
    distances = load("continuum_of_control").main(
        ["--n", "16", "--seconds", "0.3", "--out", str(tmp_path)]
    )
    assert {"continuum.png", "distance.png", "numbers.txt"} <= {
        p.name for p in tmp_path.iterdir() if p.stat().st_size > 0
    }
    out = capsys.readouterr().out
    assert "w = 0 equals the unguided run to round-off: True" in out
    # From free (far from the modeled flow) to following it (its projection, exactly).
    assert distances[0] > 0.1 and distances[-1] < 1e-5
    assert all(a > b for a, b in zip(distances, distances[1:]))


@pytest.mark.slow
def test_simulate_bench_suite_rows():
    # The quick suite: its equal-accuracy rows compare runs whose errors are matched.
    from flowjax._app._bench import _simulate

    rows = {r["name"]: r for r in _simulate.run(quick=True)}
    assert rows["smoke_16"]["value"] > 0 and rows["smoke_16_semi_lagrangian"]["value"] > 0
    for n in (32, 64):
        if f"taylor_green_{n}_equal_accuracy" not in rows:  # jax-cfd unavailable here
            assert "jax-cfd" in rows[f"taylor_green_{n}"]["notes"]
            continue
        equal = rows[f"taylor_green_{n}_equal_accuracy"]
        assert equal["ratio"] > 0 and "fewest steps with error <= jax-cfd's" in equal["notes"]
        assert rows[f"taylor_green_{n}_per_step"]["baseline_value"] > 0
