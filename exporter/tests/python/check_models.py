"""Checks the ONNX models rafail-exporter writes, with the official `onnx` package.

Usage: check_models.py DIR

For every `*.onnx` file under DIR (recursively):

- `onnx.checker.check_model(path, full_check=True)` (IR, opset, every node against its
  operator schema, and strict shape inference);
- the declared graph outputs are cleared and inferred again with
  `onnx.shape_inference.infer_shapes(strict_mode=True)`: the inferred shapes and types must equal
  the declared ones, and every input and output must have a fully static shape;
- if the directory holds a `manifest.json`, the model's entry must list the same inputs and
  outputs (names and shapes).

For every directory with an `expected.json` (written by the Rust test from the runtime's
reference implementations), the models are run with `onnx.reference.ReferenceEvaluator` on
the inputs given there and compared with the expected outputs (max abs error).

Prints one line per model and per numeric check; exits 1 on any failure.
"""

import json
import sys
import traceback
from pathlib import Path

import numpy as np
import onnx
from onnx import checker, shape_inference
from onnx.reference import ReferenceEvaluator

FLOAT = onnx.TensorProto.FLOAT
OPSET = 17


def signature(value_info):
    t = value_info.type.tensor_type
    dims = []
    for d in t.shape.dim:
        if not d.HasField("dim_value") or d.dim_value <= 0:
            raise AssertionError(f"{value_info.name}: dimension {d} is not static")
        dims.append(d.dim_value)
    return value_info.name, t.elem_type, dims


def check_model(path, manifest):
    checker.check_model(str(path), full_check=True)
    model = onnx.load(str(path))
    opsets = {(o.domain, o.version) for o in model.opset_import}
    if opsets != {("", OPSET)}:
        raise AssertionError(f"opset imports {opsets}, expected only ('', {OPSET})")
    inputs = [signature(v) for v in model.graph.input]
    outputs = [signature(v) for v in model.graph.output]
    for name, elem, _ in inputs + outputs:
        if elem != FLOAT:
            raise AssertionError(f"{name}: element type {elem}, expected FLOAT")

    stripped = onnx.ModelProto()
    stripped.CopyFrom(model)
    for o in stripped.graph.output:
        o.type.tensor_type.ClearField("shape")
    inferred = shape_inference.infer_shapes(
        stripped, check_type=True, strict_mode=True, data_prop=True
    )
    got = [signature(v) for v in inferred.graph.output]
    if got != outputs:
        raise AssertionError(f"inferred outputs {got}, declared {outputs}")

    if manifest is not None:
        entries = [m for m in manifest["models"] if m["file"] == path.name]
        if len(entries) != 1:
            raise AssertionError(f"{len(entries)} manifest entries for {path.name}")
        entry = entries[0]
        for kind, actual in (("inputs", inputs), ("outputs", outputs)):
            listed = [(t["name"], t["shape"]) for t in entry[kind]]
            if listed != [(n, s) for n, _, s in actual]:
                raise AssertionError(f"manifest {kind} {listed}, model {actual}")
            if any(t["dtype"] != "float32" for t in entry[kind]):
                raise AssertionError(f"manifest {kind} dtypes {entry[kind]}")
    return inputs, outputs


def compare(label, got, expected, tol):
    got = np.asarray(got, dtype=np.float32).reshape(-1)
    expected = np.asarray(expected, dtype=np.float32).reshape(-1)
    if got.shape != expected.shape:
        raise AssertionError(f"{label}: shape {got.shape}, expected {expected.shape}")
    err = float(np.max(np.abs(got - expected))) if got.size else 0.0
    if not np.isfinite(got).all() or err > tol:
        raise AssertionError(f"{label}: max abs error {err:.3e} > {tol:.0e}")
    return err


def run(path, feeds):
    return ReferenceEvaluator(str(path)).run(None, feeds)[0]


def check_numbers(directory, expected):
    """Yields (label, error, tolerance) per numeric check; raises on the first failure."""
    tol = expected["tolerance"]
    cloud = np.asarray(expected["cloud"], dtype=np.float32)[None, :, :]
    latent = run(directory / "encoder.onnx", {"cloud": cloud})
    for key in ("latent_reference", "latent_runtime"):
        if key in expected:
            err = compare(f"encoder.onnx vs {key}", latent, expected[key], tol)
            yield f"encoder.onnx vs {key}", err
    z = np.asarray(expected["latent_reference"], dtype=np.float32)[None, :]
    progress = np.asarray([[expected["progress"]]], dtype=np.float32)
    for rnd in expected["rnd"]:
        score = run(directory / rnd["file"], {"latent": z, "progress": progress})
        # Scores are squared errors of any magnitude: the tolerance is relative above 1.
        scale = max(1.0, abs(rnd["score"]))
        label = f"{rnd['file']} score"
        err = compare(label, score, [rnd["score"]], tol * scale)
        yield label, err
    features = np.asarray(expected["features"], dtype=np.float32)[None, :]
    estimate = run(directory / "aux.onnx", {"features": features})
    yield "aux.onnx estimate", compare("aux.onnx estimate", estimate, expected["estimate"], tol)


def main():
    if len(sys.argv) != 2:
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    root = Path(sys.argv[1])
    paths = sorted(root.rglob("*.onnx"))
    if not paths:
        print(f"no .onnx files under {root}", file=sys.stderr)
        return 1
    failures = 0
    manifests = {}
    for path in paths:
        directory = path.parent
        if directory not in manifests:
            m = directory / "manifest.json"
            manifests[directory] = json.loads(m.read_text()) if m.exists() else None
        label = path.relative_to(root)
        try:
            inputs, outputs = check_model(path, manifests[directory])
            ins = ", ".join(f"{n}{s}" for n, _, s in inputs)
            outs = ", ".join(f"{n}{s}" for n, _, s in outputs)
            print(f"ok: {label}: {ins} -> {outs}")
        except Exception as e:  # report every model, then fail
            failures += 1
            print(f"FAIL: {label}: {type(e).__name__}: {e}")
    for directory in sorted({p.parent for p in paths}):
        expected_path = directory / "expected.json"
        if not expected_path.exists():
            continue
        label = directory.relative_to(root)
        try:
            expected = json.loads(expected_path.read_text())
            for check, err in check_numbers(directory, expected):
                print(f"ok: {label}/{check}: max abs error {err:.2e}")
        except Exception as e:
            failures += 1
            print(f"FAIL: {label}: {type(e).__name__}: {e}")
            traceback.print_exc(file=sys.stderr)
    if failures:
        print(f"{failures} failure(s)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
