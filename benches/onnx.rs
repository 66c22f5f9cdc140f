//! The native runtime against onnxruntime on the same weights, one thread each:
//!
//! - `onnx-tick/<task>/{native,ort}`: one detector tick of each compiled task (observation
//!   filled to `OBSERVATION_POINTS`, every relationship observed, policy estimates given),
//!   `Detector::evaluate` against `Detector::evaluate_with` over the exported models in
//!   onnxruntime (intra-op threads 1);
//! - `onnx-encoder/<n>pts/{native,ort}`: the DGCNN encoder alone (widths 64/64/128, k = 16,
//!   shared 256, latent 64, as in the `runtime` bench) at 256 and 512 points.
//!
//! Besides criterion's estimates each case prints the median and worst of a fixed number of
//! timed runs, and the bench writes them as a markdown table with the native/ort ratio to
//! `target/onnx-bench.md` (`bash scripts/bench-onnx.sh` runs it and puts the table into the
//! README). Needs onnxruntime's library (`bash scripts/setup-onnxruntime.sh`); without it the
//! bench says so and measures nothing.

mod common;

use std::fmt::Write as _;
use std::hint::black_box;
use std::time::Duration;

use common::ms;
use criterion::{Criterion, criterion_group, criterion_main};
use rafail::runtime::bundle::Bundle;
use rafail::runtime::encoder::Encoder;
use rafail::runtime::layout::{self, EncoderLayout, PAIR_FEATURES};
use rafail::runtime::prng::SplitMix64;
use rafail::runtime::synthetic::{self, SceneSpec};
use rafail::runtime::{SimdLevel, Slot};
use rafail_ort::{OrtModel, OrtNetworks, OrtOptions};

/// Median and worst of `runs` timed calls of `f`.
fn timed(runs: usize, f: impl FnMut()) -> (Duration, Duration) {
    let (median, _, worst) = common::timed(runs, f);
    (median, worst)
}

/// One row of the table: native and ort (median, worst).
struct Row {
    case: String,
    native: (Duration, Duration),
    ort: (Duration, Duration),
    note: String,
}

fn ticks(c: &mut Criterion, rows: &mut Vec<Row>) {
    let options = OrtOptions::default();
    for name in rafail::compiled::TASK_NAMES {
        rafail::with_task!(name, t => {
            let bundle = Bundle::random(&t::TASK, 1);
            let mut det = t::Detector::boxed(&t::TASK).unwrap();
            det.load_bundle(&bundle).unwrap();
            let mut networks = OrtNetworks::from_bundle(&t::TASK, &bundle, &options).unwrap();
            let spec = SceneSpec::full(&t::TASK);
            let mut observations: Vec<Box<t::Observation>> = (0..8)
                .map(|i| {
                    let mut obs = Box::new(t::Observation::default());
                    synthetic::fill(&mut obs, &t::TASK, &spec, 9, i + 1, 0);
                    obs
                })
                .collect();
            let mut seq = 0_u64;
            let mut i = 0;
            // A fresh observation every tick (never stale); `ort` chooses the backend.
            let mut tick = |det: &mut t::Detector, networks: &mut OrtNetworks, ort: bool| {
                seq += 1;
                i = (i + 1) % observations.len();
                let obs = &mut observations[i];
                obs.seq = seq;
                let slot = Slot { tick: seq, release_ns: 0 };
                let report = if ort {
                    det.evaluate_with(Some(obs), slot, networks)
                } else {
                    det.evaluate(Some(obs), slot)
                };
                assert_eq!(report.status, rafail::runtime::TickStatus::Evaluated);
                black_box(report.relationships[0].score);
            };
            let mut group = c.benchmark_group(format!("onnx-tick/{name}"));
            group.bench_function("native", |b| b.iter(|| tick(&mut det, &mut networks, false)));
            group.bench_function("ort", |b| b.iter(|| tick(&mut det, &mut networks, true)));
            group.finish();
            let native = timed(200, || tick(&mut det, &mut networks, false));
            let ort = timed(200, || tick(&mut det, &mut networks, true));
            rows.push(Row {
                case: format!("tick, {name} ({} relationships)", t::RELATIONSHIPS),
                native,
                ort,
                note: format!("deadline {:.0} ms", t::DEADLINE_NS as f64 / 1e6),
            });
        }, _ => unreachable!());
    }
}

const WIDTHS: [usize; 3] = [64, 64, 128];
const ENC: usize = layout::encoder_params(&WIDTHS, 256, 64);

fn encoder_at<const P: usize>(c: &mut Criterion, rows: &mut Vec<Row>) {
    let layout = EncoderLayout::new(&WIDTHS, 256, 64).unwrap();
    let mut enc = Encoder::<P, 16, 128, 256, 256, 64, ENC>::boxed(layout, 16).unwrap();
    let mut rng = SplitMix64::new(5);
    let weights: Vec<f32> = (0..layout.total).map(|_| 0.2 * rng.next_signed()).collect();
    enc.set_weights(&weights).unwrap();
    enc.set_simd_level(SimdLevel::detect());
    for (i, p) in enc.cloud_mut().iter_mut().enumerate() {
        let a = i < P / 2;
        *p = [
            0.1 * rng.next_signed(),
            0.1 * rng.next_signed(),
            0.1 * rng.next_signed(),
            if a { 1.0 } else { 0.0 },
            if a { 0.0 } else { 1.0 },
        ];
    }
    let cloud: Vec<f32> = enc.cloud().as_flattened().to_vec();
    let bytes = rafail_exporter::encoder_model(&layout, P, 16, &weights);
    let mut model = OrtModel::from_bytes("encoder.onnx", &bytes, &OrtOptions::default()).unwrap();
    let mut latent = vec![0.0_f32; 64];
    let shape = [1, P, PAIR_FEATURES];
    // Same numbers from both before timing them.
    model.run(&[(&shape, &cloud)], &mut latent).unwrap();
    let err = latent
        .iter()
        .zip(enc.forward())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0_f32, f32::max);
    assert!(
        err <= 1e-4,
        "encoder {P} points: native and ort differ by {err}"
    );

    let mut group = c.benchmark_group(format!("onnx-encoder/{P}pts"));
    group.bench_function("native", |b| b.iter(|| black_box(enc.forward()[0])));
    group.bench_function("ort", |b| {
        b.iter(|| {
            model.run(&[(&shape, &cloud)], &mut latent).unwrap();
            black_box(latent[0]);
        });
    });
    group.finish();
    let native = timed(200, || {
        black_box(enc.forward()[0]);
    });
    let ort = timed(200, || {
        model.run(&[(&shape, &cloud)], &mut latent).unwrap();
        black_box(latent[0]);
    });
    rows.push(Row {
        case: format!("encoder, {P} points"),
        native,
        ort,
        note: format!(
            "native {}, max abs difference {err:.1e}",
            enc.simd_level().as_str()
        ),
    });
}

fn machine() -> String {
    format!(
        "{}, native {} path, onnxruntime {} (intra-op threads 1)",
        common::cpu_and_cores(),
        SimdLevel::detect().as_str(),
        rafail_ort::ONNXRUNTIME_VERSION
    )
}

fn table(rows: &[Row]) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "Measured on: {}.\n", machine());
    let _ = writeln!(
        out,
        "| case | native median / worst | onnxruntime median / worst | ort / native (median) | note |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|");
    for row in rows {
        let _ = writeln!(
            out,
            "| {} | {:.2} / {:.2} ms | {:.2} / {:.2} ms | {:.1}x | {} |",
            row.case,
            ms(row.native.0),
            ms(row.native.1),
            ms(row.ort.0),
            ms(row.ort.1),
            row.ort.0.as_secs_f64() / row.native.0.as_secs_f64(),
            row.note
        );
    }
    out
}

fn onnx(c: &mut Criterion) {
    if !rafail_ort::library_available() {
        eprintln!(
            "onnx bench: no onnxruntime library at {}; run `{}`",
            rafail_ort::library_path(None).display(),
            rafail_ort::SETUP
        );
        return;
    }
    let mut rows = Vec::new();
    ticks(c, &mut rows);
    encoder_at::<256>(c, &mut rows);
    encoder_at::<512>(c, &mut rows);
    let table = table(&rows);
    print!("{table}");
    common::write_table("onnx-bench.md", &table);
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    targets = onnx
}
criterion_main!(benches);
