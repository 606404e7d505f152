"""`flowjax render --merge`: join the folders of `--frames A:B` runs into one run's folder.

A render farm renders one scene as several jobs, each `flowjax render SCENE --frames A:B`
(frames `A <= k < B` of the scene's animation). Every job simulates the whole animation,
so each frame's files are those of one whole run, byte for byte; the files of many frames
(the USD file, the particle cache) hold the job's frames only. This joins them: the
frames' files are copied, the caches concatenated over time, the USD files' time samples
written into one layer, and one `render.json` says what the joined folder holds.
"""

import json
import sys
from pathlib import Path

from ._common import EXIT_INVALID, EXIT_OK, _error, _prepare_out

# The folders whose files each belong to one frame.
FRAME_FOLDERS = ("frames", "renders", "motion", "velocity", "volumes", "meshes", "particles")
CACHE = "particles.npz"
HELPER = "blender_import.py"
# What every share of one scene's render must agree on.
_SAME = ("scene", "frames", "dt", "start_frame", "outputs")


def _read_share(folder: Path) -> dict | None:
    path = folder / "render.json"
    try:
        summary = json.loads(path.read_text())
    except FileNotFoundError:
        _error(f"--merge: {folder} has no render.json: not a flowjax render folder")
        return None
    except (OSError, ValueError) as e:
        _error(f"--merge: cannot read {path}: {e}")
        return None
    if not isinstance(summary, dict) or "frame_range" not in summary:
        _error(f"--merge: {path} has no frame_range: written by an older flowjax")
        return None
    return summary


def merge_renders(pieces: list[str], out: str, *, scene: str | None = None) -> int:
    """Join the render folders `pieces` (of `--frames A:B` runs of one scene) into `out`."""
    import numpy as np

    from ..._files._atomic import atomic_write_bytes
    from ..._files._write import write_json
    from ..._io._cache import load_particle_cache, write_particle_cache

    folders = [Path(p) for p in pieces]
    shares = []
    for folder in folders:
        summary = _read_share(folder)
        if summary is None:
            return EXIT_INVALID
        shares.append((tuple(summary["frame_range"]), folder, summary))
    shares.sort(key=lambda s: s[0])
    first = shares[0][2]
    for (a, b), folder, summary in shares:
        for key in _SAME:
            if summary.get(key) != first.get(key):
                _error(
                    f"--merge: {folder} is not a share of the same render as {shares[0][1]}: "
                    f"its {key} is {summary.get(key)!r}, not {first.get(key)!r}"
                )
                return EXIT_INVALID
    if scene is not None and Path(scene).resolve() != Path(first["scene"]).resolve():
        _error(f"--merge: the folders are renders of {first['scene']}, not of {scene}")
        return EXIT_INVALID
    for (_, b), (c, _), folder in zip(
        [s[0] for s in shares], [s[0] for s in shares[1:]], [s[1] for s in shares[1:]]
    ):
        if c != b:
            what = "overlaps the one before" if c < b else f"leaves frames {b} to {c - 1} out"
            _error(f"--merge: {folder} (frames {c}:...) {what}")
            return EXIT_INVALID
    target = _prepare_out(out)
    if target is None:
        return EXIT_INVALID
    if any(target.resolve() == f.resolve() for f in folders):
        _error(f"--merge: --out {target} is one of the folders to join")
        return EXIT_INVALID

    # The frames' files: disjoint by construction (each names its frame).
    copied: set[Path] = set()
    for _, folder, _ in shares:
        for name in FRAME_FOLDERS:
            for src in sorted((folder / name).rglob("*")) if (folder / name).is_dir() else []:
                if not src.is_file() or src.name.startswith("."):
                    continue
                rel = src.relative_to(folder)
                if rel in copied:
                    _error(f"--merge: {rel} is in two of the folders ({folder} and another)")
                    return EXIT_INVALID
                copied.add(rel)
                atomic_write_bytes(target / rel, src.read_bytes())
    files = sorted({str(target / rel) for rel in _listed(shares)})

    if all((folder / CACHE).is_file() for _, folder, _ in shares):
        caches = [load_particle_cache(folder / CACHE) for _, folder, _ in shares]
        joined = {
            k: np.concatenate([getattr(c, k) for c in caches])
            for k in ("positions", "velocities", "ids", "alive", "ages", "times")
        }
        write_particle_cache(
            target / CACHE,
            joined.pop("positions"),
            joined.pop("times"),
            **joined,
        )
    usd = [p for p in shares[0][1].iterdir() if p.suffix in (".usd", ".usda", ".usdc")]
    for stage_file in usd:
        _merge_usd([folder / stage_file.name for _, folder, _ in shares], target / stage_file.name)
    if (shares[0][1] / HELPER).is_file():
        atomic_write_bytes(target / HELPER, (shares[0][1] / HELPER).read_bytes())

    summary = dict(first)
    summary["frame_range"] = [shares[0][0][0], shares[-1][0][1]]
    summary["files"] = files
    summary["wall_seconds"] = sum(float(s.get("wall_seconds", 0.0)) for _, _, s in shares)
    summary["merged_from"] = [str(f) for _, f, _ in shares]
    write_json(target / "render.json", summary)
    a, b = summary["frame_range"]
    print(
        f"render --merge: frames {a} to {b - 1} from {len(shares)} folders into {target}",
        file=sys.stderr,
    )
    return EXIT_OK


def _listed(shares) -> list[Path]:
    # Every share lists its files (and patterns) under its own folder.
    out = []
    for _, folder, summary in shares:
        for f in summary.get("files", []):
            try:
                out.append(Path(f).relative_to(folder))
            except ValueError:
                continue
    return out


def _merge_usd(sources: list[Path], target: Path) -> None:
    """One USD file with every time sample of `sources` (the shares of one render, whose
    prims and attributes are the same, each with the samples of its own frames)."""
    from pxr import Sdf

    from ..._files._atomic import atomic_write_with

    layers = [Sdf.Layer.FindOrOpen(str(p)) for p in sources]
    for p, layer in zip(sources, layers):
        if layer is None:
            raise ValueError(f"render --merge: cannot open {p} as USD")

    def write(tmp: Path) -> None:
        merged = Sdf.Layer.CreateAnonymous(tmp.suffix)
        merged.TransferContent(layers[0])
        for layer in layers[1:]:
            paths = []
            layer.Traverse(Sdf.Path.absoluteRootPath, paths.append)
            for path in paths:
                if not path.IsPropertyPath():
                    continue
                for t in layer.ListTimeSamplesForPath(path):
                    merged.SetTimeSample(path, t, layer.QueryTimeSample(path, t))
        merged.startTimeCode = min(layer.startTimeCode for layer in layers)
        merged.endTimeCode = max(layer.endTimeCode for layer in layers)
        if not merged.Export(str(tmp)):
            raise OSError(f"USD could not write {tmp}")

    atomic_write_with(target, write, owner="render --merge")
