#!/usr/bin/env python3
"""Reads an episode store with Python zarr and prints what it holds as one JSON object.

    python3 read_store.py STORE

Output: {"zarr_format": 2|3, "attributes": {...}, "arrays": {NAME: {"shape": [...],
"dtype": "float32", "sum": float64 sum of all values, NaN skipped}}}, for every array under
data/ and meta/.
`tests/python_interop.rs` runs it on stores written by rafail-data, to check that Python tools
(DP3/ManiFlow loaders) read them, and compares with the sums of what was written.
"""

import json
import sys

import numpy as np
import zarr


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: read_store.py STORE")
    root = zarr.open_group(sys.argv[1], mode="r")
    arrays = {}
    for group_name in ("data", "meta"):
        group = root[group_name]
        for name, array in sorted(group.arrays()):
            values = array[...]
            arrays[f"{group_name}/{name}"] = {
                "shape": list(values.shape),
                "dtype": str(values.dtype),
                # NaN marks "none" in meta/perturbation; JSON has no NaN.
                "sum": float(np.nansum(np.asarray(values, dtype=np.float64))),
            }
    print(
        json.dumps(
            {
                "zarr_format": root.metadata.zarr_format,
                "attributes": dict(root.attrs),
                "arrays": arrays,
            },
            sort_keys=True,
        )
    )


if __name__ == "__main__":
    main()
