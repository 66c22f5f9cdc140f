#!/usr/bin/env python3
"""Writes two small episode stores with Python zarr, for rafail-data's interoperability test.

    python3 write_store.py OUT_DIR

creates OUT_DIR/v2.zarr (zarr format 2, numcodecs Blosc like DP3/ManiFlow, no label or ground
truth arrays: a plain demonstration set, extra colour channels in the point cloud) and
OUT_DIR/v3.zarr (zarr format 3 with zarr's default zstd compression, every optional array,
the rollout modes included).
Both hold task `pickplace` with the entities in another order than the spec
(bowl, gripper, cylinder), so the reader's remapping by name is exercised.

rafail's reader refuses a missing chunk of a data array (zarr would read it as the fill value),
and zarr-python 3 leaves out chunks equal to the fill value unless told otherwise: the stores are
written with `array.write_empty_chunks` on. OUT_DIR/v3-blank-depth.zarr is v3.zarr with frames
0 and 1 of data/depth at 0 (no return, all of its chunk 0) and the same setting; and
OUT_DIR/v3-blank-depth-default.zarr the same with zarr's default, which leaves that chunk out.

Every value is an exact function of its indices (integers, or integers divided by a power of
two, which float32 represents exactly); `tests/python_interop.rs` recomputes them in Rust.
Keep the two in step.
"""

import sys
from pathlib import Path

import numcodecs
import numpy as np
import zarr

EPISODE_ENDS = [3, 7]
T = EPISODE_ENDS[-1]
N = 16  # points per frame
H, W = 4, 5  # image size
R = 3  # relationships of pickplace
ENTITIES = ["bowl", "gripper", "cylinder"]
ENTITY_CYCLE = [0, 1, 2, 255]


def point_cloud(channels):
    t, n, c = np.meshgrid(np.arange(T), np.arange(N), np.arange(channels), indexing="ij")
    return (t * 1000 + n * 10 + c).astype(np.float32) / np.float32(1024)


def point_entity():
    t, n = np.meshgrid(np.arange(T), np.arange(N), indexing="ij")
    return np.array(ENTITY_CYCLE, dtype=np.uint8)[(t + n) % 4]


def state():
    t, k = np.meshgrid(np.arange(T), np.arange(8), indexing="ij")
    return (t * 10 + k).astype(np.float32) / np.float32(8)


def img():
    t, h, w, ch = np.meshgrid(
        np.arange(T), np.arange(H), np.arange(W), np.arange(3), indexing="ij"
    )
    return ((t * 7 + h * 5 + w * 3 + ch) % 256).astype(np.uint8)


def depth():
    t, h, w = np.meshgrid(np.arange(T), np.arange(H), np.arange(W), indexing="ij")
    return (t + h + w).astype(np.float32) / np.float32(4)


def progress():
    return np.arange(T).astype(np.float32) / np.float32(8)


def importance():
    t, r = np.meshgrid(np.arange(T), np.arange(R), indexing="ij")
    return ((t + r) % 4).astype(np.float32) / np.float32(4)


def blank(values):
    """`values` with frames 0 and 1 at 0: all of the first chunk of data/depth."""
    values = values.copy()
    values[:2] = 0
    return values


def attributes():
    return {"task": "pickplace", "entities": ENTITIES, "fps": 10}


ROLLOUT_MODES = ["demo", "harmless", "wrong_place"]


def write_v2(path):
    root = zarr.open_group(path, mode="w", zarr_format=2)
    root.attrs.update(attributes())
    # DP3/ManiFlow use Blosc; two configurations so both shuffles are read.
    zstd_bit = numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.BITSHUFFLE)
    lz4_byte = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.SHUFFLE)
    arrays = {
        "data/point_cloud": (point_cloud(6), (2, N, 6), zstd_bit),
        "data/point_entity": (point_entity(), (2, N), lz4_byte),
        "data/state": (state(), (4, 8), lz4_byte),
        "data/img": (img(), (3, H, W, 3), zstd_bit),
        "meta/episode_ends": (np.array(EPISODE_ENDS, dtype=np.int64), (2,), lz4_byte),
    }
    for name, (data, chunks, compressor) in arrays.items():
        array = root.create_array(
            name, shape=data.shape, dtype=data.dtype, chunks=chunks, compressors=compressor
        )
        array[...] = data


def write_v3(path, blank_depth=False):
    root = zarr.open_group(path, mode="w", zarr_format=3)
    root.attrs.update(attributes())
    root.attrs["rollout_modes"] = ROLLOUT_MODES
    arrays = {
        "data/point_cloud": (point_cloud(4), (3, N, 4)),
        "data/point_entity": (point_entity(), (3, N)),
        "data/state": (state(), (5, 8)),
        "data/img": (img(), (2, H, W, 3)),
        "data/depth": (blank(depth()) if blank_depth else depth(), (2, H, W)),
        "data/progress": (progress(), (4,)),
        "data/importance": (importance(), (4, R)),
        "meta/episode_ends": (np.array(EPISODE_ENDS, dtype=np.int64), (2,)),
        "meta/episode_success": (np.array([1, 0], dtype=np.uint8), (2,)),
        "meta/failure_step": (np.array([-1, 2], dtype=np.int64), (2,)),
        "meta/failure_relationship": (np.array([-1, 1], dtype=np.int64), (2,)),
        "meta/rollout_mode": (np.array([1, 2], dtype=np.uint8), (2,)),
        "meta/perturbation": (np.array([np.nan, 0.125], dtype=np.float32), (2,)),
        "meta/distractors": (np.array([3, 0], dtype=np.uint8), (2,)),
    }
    for name, (data, chunks) in arrays.items():
        # compressors left at zarr's default: zstd for format 3.
        array = root.create_array(name, shape=data.shape, dtype=data.dtype, chunks=chunks)
        array[...] = data


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: write_store.py OUT_DIR")
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    with zarr.config.set({"array.write_empty_chunks": True}):
        write_v2(str(out / "v2.zarr"))
        write_v3(str(out / "v3.zarr"))
        write_v3(str(out / "v3-blank-depth.zarr"), blank_depth=True)
    with zarr.config.set({"array.write_empty_chunks": False}):
        write_v3(str(out / "v3-blank-depth-default.zarr"), blank_depth=True)


if __name__ == "__main__":
    main()
