"""What OpenVDB itself reads from `.vdb` files, as JSON.

Run in Debian's Python with Debian's OpenVDB bindings (`python3-openvdb`, OpenVDB 10.0.1,
module `pyopenvdb`), not in flowjax's environment: tests/test_vdb_readers.py runs

    /usr/bin/python3 tests/openvdb_check.py REPORT.json FILE.vdb ...

For every grid of every file it writes down what OpenVDB read: the name, the grid type,
class, vector type and half-float flag, the background, the voxel size, the world
position of a few voxels (`indexToWorld`), the metadata, and every active voxel's
coordinates and value (as tiles count too: each active tile's voxels are listed). It
asserts nothing: the test compares the report with what flowjax wrote.
"""

import base64
import json
import sys

import numpy as np
import pyopenvdb as vdb


def encode(a) -> dict:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "b64": base64.b64encode(a).decode()}


def plain(v):
    if isinstance(v, tuple | list):
        return [plain(x) for x in v]
    if isinstance(v, bool | int | float | str):
        return v
    return str(v)


def grid_report(g) -> dict:
    coords, values, tiles = [], [], 0
    for it in g.citerOnValues():
        lo, hi = np.asarray(it.min), np.asarray(it.max)
        if it.count != 1:  # an active tile: every voxel it covers
            tiles += 1
        for c in np.stack(
            np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(lo, hi)], indexing="ij"), -1
        ).reshape(-1, 3):
            coords.append(c)
            values.append(it.value)
    probes = [(0, 0, 0), (1, 2, 3), (7, 8, 9), (40, 3, 17)]
    return {
        "name": g.name,
        "type": type(g).__name__,
        "value_type": g.valueTypeName,
        "class": str(g.gridClass),
        "vector_type": str(g.vectorType),
        "half": bool(g.saveFloatAsHalf),
        "background": plain(g.background),
        "voxel_size": list(g.transform.voxelSize()),
        "index_to_world": {str(list(p)): list(g.transform.indexToWorld(p)) for p in probes},
        "metadata": {k: plain(v) for k, v in g.metadata.items()},
        "active_voxel_count": int(g.activeVoxelCount()),
        "leaf_count": int(g.leafCount()),
        "tiles": tiles,
        "coords": encode(np.asarray(coords, np.int64).reshape(-1, 3)),
        "values": encode(np.asarray(values, np.float32)),
    }


def main() -> None:
    report_path, *files = sys.argv[1:]
    report = {"library": list(vdb.LIBRARY_VERSION), "format": vdb.FILE_FORMAT_VERSION, "files": {}}
    for f in files:
        grids, file_meta = vdb.readAll(f)
        report["files"][f] = {
            "file_metadata": {k: plain(v) for k, v in file_meta.items()},
            "grids": [grid_report(g) for g in grids],
        }
    with open(report_path, "w") as out:
        json.dump(report, out)


if __name__ == "__main__":
    main()
