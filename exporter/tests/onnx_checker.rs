//! The exported models pass the official ONNX checker and compute what the runtime computes.
//!
//! Every compiled task's seeded random bundle (with non-trivial normalisation) is exported into
//! a temporary directory, beside an `expected.json` holding a deterministic pair cloud, the
//! latent of the runtime's naive reference encoder and of its fast encoder, and per
//! relationship the score of a naive bundle-order RND written here from the equations of
//! `firmware_like_runtime::rnd`, plus the estimator's output. `tests/python/check_models.py`
//! then runs `onnx.checker.check_model(full_check=True)` and strict shape inference on every
//! model, checks the manifest's signatures, and runs the models with
//! `onnx.reference.ReferenceEvaluator` against `expected.json` (max abs error 1e-4).
//!
//! The interpreter is `$RAFAIL_PYTHON`, else the workspace's `.venv/bin/python` when it exists,
//! else `python3`; it needs `pip install -r exporter/tests/python/requirements.txt`. Without it
//! the test prints why and passes, unless `RAFAIL_REQUIRE_PYTHON` is set (CI sets it), then it
//! fails.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use firmware_like_runtime::bundle::{Bundle, Shapes};
use firmware_like_runtime::layout::{
    AuxLayout, Dense, EncoderLayout, Mlp, PAIR_FEATURES, RndLayout, aux_inputs,
};
use firmware_like_runtime::prng::SplitMix64;
use firmware_like_runtime::reference::NaiveEncoder;
use firmware_like_runtime::tables::TaskTable;
use serde_json::json;

/// Max abs error allowed between the ONNX reference evaluation and the Rust references.
const TOLERANCE: f64 = 1e-4;

fn python() -> PathBuf {
    if let Some(python) = std::env::var_os("RAFAIL_PYTHON") {
        return PathBuf::from(python);
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    if venv.exists() {
        venv
    } else {
        PathBuf::from("python3")
    }
}

/// The interpreter, or `None` (after saying why) when it or onnx is missing and Python is not
/// required.
fn python_with_onnx() -> Option<PathBuf> {
    let python = python();
    let probe = Command::new(&python)
        .args([
            "-c",
            "import numpy, onnx, onnx.reference; \
             v = tuple(int(x) for x in onnx.__version__.split('.')[:2]); \
             assert v >= (1, 16), 'onnx ' + onnx.__version__",
        ])
        .output();
    let why = match probe {
        Ok(out) if out.status.success() => return Some(python),
        Ok(out) => format!(
            "`{}` cannot import onnx>=1.16 and numpy: {}",
            python.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        ),
        Err(err) => format!("cannot run `{}`: {err}", python.display()),
    };
    let install = "install with `python3 -m venv .venv && .venv/bin/pip install -r \
                   exporter/tests/python/requirements.txt` or set RAFAIL_PYTHON";
    assert!(
        std::env::var_os("RAFAIL_REQUIRE_PYTHON").is_none(),
        "RAFAIL_REQUIRE_PYTHON is set but {why}; {install}"
    );
    // Straight to stderr, not through `eprintln!`, which the test harness captures: the skip
    // must show in the output of a plain `cargo test`.
    let _ = writeln!(
        std::io::stderr(),
        "skipping the ONNX checker test: {why}; {install}"
    );
    None
}

fn layouts(task: &TaskTable) -> (EncoderLayout, RndLayout, AuxLayout) {
    let shapes = Shapes::of(task);
    (
        shapes.encoder_layout().unwrap(),
        shapes.rnd_layout().unwrap(),
        shapes.aux_layout().unwrap(),
    )
}

/// A random bundle whose normalisation is not the identity (so the exported reciprocals and
/// means matter).
fn bundle(task: &TaskTable, seed: u64) -> Bundle {
    let mut bundle = Bundle::random(task, seed);
    let (_, rnd, aux) = layouts(task);
    let mut rng = SplitMix64::new(seed ^ 0x5eed);
    for block in &mut bundle.rnd {
        for v in &mut block.params[rnd.mean..rnd.mean + rnd.latent] {
            *v = 0.05 * rng.next_signed();
        }
        for v in &mut block.params[rnd.std..rnd.std + rnd.latent] {
            *v = 0.1 + 0.2 * rng.next_f32();
        }
    }
    for v in &mut bundle.estimator[aux.mean..aux.mean + aux.inputs] {
        *v = 0.3 * rng.next_signed();
    }
    for v in &mut bundle.estimator[aux.std..aux.std + aux.inputs] {
        *v = 0.2 + rng.next_f32();
    }
    bundle
}

/// Two entities' points around two centres, one-hot of entity a then b.
fn cloud(points: usize, seed: u64) -> Vec<[f32; PAIR_FEATURES]> {
    let mut rng = SplitMix64::new(seed);
    (0..points)
        .map(|i| {
            let a = i < points / 2;
            let centre = if a { -0.05 } else { 0.05 };
            [
                centre + 0.04 * rng.next_signed(),
                0.04 * rng.next_signed(),
                0.5 * centre + 0.04 * rng.next_signed(),
                if a { 1.0 } else { 0.0 },
                if a { 0.0 } else { 1.0 },
            ]
        })
        .collect()
}

/// `W x + b` with `W` `[fan_out][fan_in]` (bundle order), sequential sums.
fn dense(params: &[f32], layer: &Dense, x: &[f32]) -> Vec<f32> {
    (0..layer.fan_out)
        .map(|o| {
            let w = &params[layer.weight + o * layer.fan_in..][..layer.fan_in];
            let mut u = params[layer.bias + o];
            for (&w, &x) in w.iter().zip(x) {
                u += w * x;
            }
            u
        })
        .collect()
}

fn relu(v: f32) -> f32 {
    v.max(0.0)
}

/// The MLP's hidden layers ReLU (`h = ReLU(gamma * (W h + c) + beta)` with `film`), output
/// linear.
fn mlp(params: &[f32], mlp: &Mlp, x: &[f32], film: Option<&[f32]>) -> Vec<f32> {
    let layers = mlp.layers();
    let mut h = x.to_vec();
    let mut at = 0;
    for (l, layer) in layers.iter().enumerate() {
        let mut y = dense(params, layer, &h);
        if l + 1 < layers.len() {
            let w = layer.fan_out;
            for (o, v) in y.iter_mut().enumerate() {
                *v = match film {
                    Some(f) => relu(f[at + o] * *v + f[at + w + o]),
                    None => relu(*v),
                };
            }
            at += 2 * w;
        }
        h = y;
    }
    h
}

/// The RND score from bundle-order parameters, as `firmware_like_runtime::rnd` documents it.
fn naive_rnd(layout: &RndLayout, params: &[f32], z: &[f32], progress: f32) -> f32 {
    let n = layout.latent;
    let u: Vec<f32> = (0..n)
        .map(|c| (z[c] - params[layout.mean + c]) / params[layout.std + c])
        .collect();
    let film = |hidden: &Dense, out: &Dense| {
        let h: Vec<f32> = dense(params, hidden, &[progress])
            .into_iter()
            .map(relu)
            .collect();
        dense(params, out, &h)
    };
    let target_film = film(&layout.target_film_hidden, &layout.target_film_out);
    let t = mlp(params, &layout.target, &u, Some(&target_film));
    let predictor_film = film(&layout.film_hidden, &layout.film_out);
    let q = mlp(params, &layout.predictor, &u, Some(&predictor_film));
    t.iter()
        .zip(&q)
        .map(|(t, q)| (t - q) * (t - q))
        .sum::<f32>()
        / t.len() as f32
}

/// The estimator's outputs from raw features, as `firmware_like_runtime::estimator` documents.
fn naive_aux(layout: &AuxLayout, params: &[f32], features: &[f32]) -> Vec<f32> {
    let x: Vec<f32> = (0..layout.inputs)
        .map(|c| (features[c] - params[layout.mean + c]) / params[layout.std + c])
        .collect();
    mlp(params, &layout.mlp, &x, None)
        .into_iter()
        .map(|v| 1.0 / (1.0 + (-v).exp()))
        .collect()
}

/// The runtime's fast encoder on `cloud`.
fn runtime_latent(task: &TaskTable, bundle: &Bundle, cloud: &[[f32; PAIR_FEATURES]]) -> Vec<f32> {
    let (layout, _, _) = layouts(task);
    rafail::with_task!(task.name, t => {
        let mut encoder = t::Encoder::boxed(layout, task.budget.knn_k).expect("task capacities");
        encoder.set_weights(&bundle.encoder).expect("valid weights");
        encoder.cloud_mut().copy_from_slice(cloud);
        encoder.forward().to_vec()
    }, _ => panic!("{} is not compiled in", task.name))
}

/// Writes `DIR/expected.json` for `task`'s export in DIR.
fn write_expected(dir: &Path, task: &TaskTable, bundle: &Bundle, seed: u64) {
    let (enc, rnd, aux) = layouts(task);
    let b = &task.budget;
    let cloud = cloud(b.points_per_pair(), seed);
    let latent = NaiveEncoder {
        layout: enc,
        k: b.knn_k,
        weights: bundle.encoder.clone(),
    }
    .forward(&cloud);
    let runtime = runtime_latent(task, bundle, &cloud);
    let progress = 0.37_f32;
    let rnds: Vec<_> = task
        .relationships
        .iter()
        .zip(&bundle.rnd)
        .map(|(info, block)| {
            json!({
                "file": rafail_exporter::rnd_file_name(info.name),
                "score": naive_rnd(&rnd, &block.params, &latent, progress),
            })
        })
        .collect();
    let mut rng = SplitMix64::new(seed ^ 0xfea7);
    let features: Vec<f32> = (0..aux_inputs(task.entities.len()))
        .map(|_| rng.next_signed())
        .collect();
    let estimate = naive_aux(&aux, &bundle.estimator, &features);
    let expected = json!({
        "tolerance": TOLERANCE,
        "cloud": cloud,
        "latent_reference": latent,
        "latent_runtime": runtime,
        "progress": progress,
        "rnd": rnds,
        "features": features,
        "estimate": estimate,
    });
    std::fs::write(
        dir.join("expected.json"),
        serde_json::to_string(&expected).unwrap(),
    )
    .unwrap();
}

#[test]
fn exported_models_pass_the_onnx_checker_and_match_the_runtime() {
    let Some(python) = python_with_onnx() else {
        return;
    };
    let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("exporter-onnx-checker");
    let _ = std::fs::remove_dir_all(&root);
    let mut models = 0;
    for (i, &task) in rafail::TASKS.iter().enumerate() {
        let seed = 11 + i as u64;
        let bundle = bundle(task, seed);
        let exported =
            rafail_exporter::export(task, &bundle).unwrap_or_else(|e| panic!("{}: {e}", task.name));
        let dir = root.join(task.name);
        let written = exported.write_dir(&dir).unwrap();
        models += written.len() - 1;
        write_expected(&dir, task, &bundle, seed);
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_models.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg(&root)
        .output()
        .expect("run python");
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    assert!(
        out.status.success(),
        "check_models.py failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ok_models = stdout
        .lines()
        .filter(|l| l.starts_with("ok: ") && l.contains(".onnx: "))
        .count();
    assert_eq!(ok_models, models, "one ok line per model:\n{stdout}");
    // Per task: encoder vs the naive and the fast encoder, each RND score, the estimator.
    let numeric = stdout
        .lines()
        .filter(|l| l.contains("max abs error"))
        .count();
    let expected: usize = rafail::TASKS
        .iter()
        .map(|t| 3 + t.relationships.len())
        .sum();
    assert_eq!(numeric, expected, "numeric checks:\n{stdout}");
}
