//! Benchmarks of the runtime core (one thread):
//!
//! - `tick/<task>`: one detector tick of each compiled task at its spec budget (the observation
//!   filled to `OBSERVATION_POINTS`, every relationship observed, policy estimates given), with
//!   random weights (timing does not depend on their values);
//! - `encoder/<n>pts/<level>`: the DGCNN encoder alone at widths 64/64/128, k = 16, shared
//!   256, latent 64, for 256 and 512 points, at every instruction-set level this CPU has, and
//!   `encoder/<n>pts/naive`: the naive reference (edge features, full sorts) beside it;
//! - `yardstick/sgemm256/<level>`: one core's throughput on a plain 256 x 256 x 256
//!   single-precision matrix product (the shared layer's shape) with the encoder's own tiles
//!   at each level, and `yardstick/sgemm256/matrixmultiply`: an independent tuned sgemm
//!   (the `matrixmultiply` crate, best level this CPU has). Each encoder time is then printed
//!   as a share of its floor: the encoder's operations (`cost::encoder_flop`) at the best
//!   throughput measured for its level in the same run, and the portable level's time as a
//!   multiple of the best level's.
//!
//! Besides criterion's estimates, each benchmark prints the median, p99 and worst of a fixed
//! number of timed runs, and the tick benchmarks the deadline and misses, so the worst case is
//! on record, and the run's table is written to `target/runtime-bench.md` (`bash
//! scripts/bench-runtime.sh` runs the bench and puts the table into the README). Setup
//! (allocation, bundle loading, observation generation) is outside the timed loops. Quick run: `cargo bench --bench runtime -- --warm-up-time 1 --measurement-time 3`.

mod common;

use std::hint::black_box;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use common::{ms, timed};
use criterion::{Criterion, criterion_group, criterion_main};
use rafail::runtime::bundle::Bundle;
use rafail::runtime::cost;
use rafail::runtime::encoder::Encoder;
use rafail::runtime::layout::{self, EncoderLayout, PAIR_FEATURES};
use rafail::runtime::prng::SplitMix64;
use rafail::runtime::reference::NaiveEncoder;
use rafail::runtime::schedule::DeadlineStats;
use rafail::runtime::synthetic::{self, SceneSpec};
use rafail::runtime::yardstick;
use rafail::runtime::{SimdLevel, Slot};

/// The rows of this run's table, in bench order.
static ROWS: Mutex<Vec<String>> = Mutex::new(Vec::new());

/// One table row: `| case | median | p99 | worst | note |`.
fn row(case: &str, (median, p99, worst): (Duration, Duration, Duration), note: &str) {
    let line = format!(
        "| {case} | {:.3} ms | {:.3} ms | {:.3} ms | {note} |",
        ms(median),
        ms(p99),
        ms(worst)
    );
    ROWS.lock().unwrap_or_else(|e| e.into_inner()).push(line);
}

fn write_table() {
    let rows = ROWS.lock().unwrap_or_else(|e| e.into_inner());
    let table = format!(
        "Measured on: {}, one thread.\n\n| case | median | p99 | worst | note |\n|---|---:|---:|---:|---|\n{}\n",
        common::cpu_and_cores(),
        rows.join("\n")
    );
    common::write_table("runtime-bench.md", &table);
}

fn ticks(c: &mut Criterion) {
    for name in rafail::compiled::TASK_NAMES {
        rafail::with_task!(name, t => {
            let mut det = t::Detector::boxed(&t::TASK).unwrap();
            det.load_bundle(&Bundle::random(&t::TASK, 1)).unwrap();
            let spec = SceneSpec::full(&t::TASK);
            let observations: Vec<Box<t::Observation>> = (0..8)
                .map(|i| {
                    let mut obs = Box::new(t::Observation::default());
                    synthetic::fill(&mut obs, &t::TASK, &spec, 9, i + 1, 0);
                    obs
                })
                .collect();
            let mut seq = 0_u64;
            let mut tick = |det: &mut t::Detector, obs: &mut t::Observation| {
                seq += 1;
                obs.seq = seq; // a fresh observation every tick (never stale)
                let report = det.evaluate(Some(obs), Slot { tick: seq, release_ns: 0 });
                black_box(report.relationships[0].score);
            };
            let mut observations = observations;
            let mut group = c.benchmark_group("tick");
            group.bench_function(name, |b| {
                let mut i = 0;
                b.iter(|| {
                    i = (i + 1) % observations.len();
                    tick(&mut det, &mut observations[i]);
                });
            });
            group.finish();

            let mut stats = DeadlineStats::new(t::DEADLINE_NS);
            let mut i = 0;
            let timing = timed(300, || {
                i = (i + 1) % observations.len();
                let start = Instant::now();
                tick(&mut det, &mut observations[i]);
                let ns = start.elapsed().as_nanos() as u64;
                stats.record(&rafail::runtime::report::TickTiming {
                    end_ns: ns,
                    missed: ns > t::DEADLINE_NS,
                    ..Default::default()
                });
            });
            let (median, p99, worst) = timing;
            row(
                &format!("tick, {name} ({} relationships, {} points, {})", t::RELATIONSHIPS, t::OBSERVATION_POINTS, det.simd_level().as_str()),
                timing,
                &format!("deadline {:.0} ms, {} misses in 300 ticks", t::DEADLINE_NS as f64 / 1e6, stats.misses),
            );
            println!(
                "tick/{name}: {} relationships, {} points, {}: median {:.3} ms, p99 {:.3} ms, worst {:.3} ms over 300 ticks; deadline {:.1} ms, {} misses (p99 bucket <= {:.3} ms)",
                t::RELATIONSHIPS,
                t::OBSERVATION_POINTS,
                det.simd_level().as_str(),
                ms(median),
                ms(p99),
                ms(worst),
                t::DEADLINE_NS as f64 / 1e6,
                stats.misses,
                stats.quantile_ns(0.99) as f64 / 1e6,
            );
        }, _ => unreachable!());
    }
}

const WIDTHS: [usize; 3] = [64, 64, 128];
const ENC: usize = layout::encoder_params(&WIDTHS, 256, 64);

/// Side of the yardstick's square matrix product.
const SGEMM_N: usize = 256;

/// Measured matrix-product throughputs (operations per second, 2 per multiply-add).
struct Yardstick {
    /// The encoder's own tiles, per level this CPU has.
    own: Vec<(SimdLevel, f64)>,
    /// `matrixmultiply::sgemm` (its best level on this CPU).
    independent: f64,
}

impl Yardstick {
    /// The throughput an encoder at `level` is measured against: its own tiles at that level,
    /// or the independent sgemm where that is faster and runs at the same level (the best).
    fn floor_rate(&self, level: SimdLevel) -> f64 {
        let own = self
            .own
            .iter()
            .find(|(l, _)| *l == level)
            .map_or(0.0, |&(_, r)| r);
        if level == SimdLevel::detect() {
            own.max(self.independent)
        } else {
            own
        }
    }
}

fn yardstick(c: &mut Criterion) -> Yardstick {
    let n = SGEMM_N;
    let mut rng = SplitMix64::new(11);
    let a: Vec<f32> = (0..n * n).map(|_| rng.next_signed()).collect();
    let b: Vec<f32> = (0..n * n).map(|_| rng.next_signed()).collect();
    let mut panels = vec![0.0; yardstick::panel_len(n, n)];
    yardstick::to_panels(&b, n, n, &mut panels);
    let mut scratch = vec![0.0; yardstick::SCRATCH_ROWS * n];
    let mut out = vec![0.0; n * n];
    let flop = 2.0 * (n * n * n) as f64;
    let rate = |median: Duration| flop / median.as_secs_f64();

    let mut group = c.benchmark_group(format!("yardstick/sgemm{n}"));
    let mut own = Vec::new();
    for level in SimdLevel::ALL.into_iter().filter(|l| l.is_supported()) {
        let mut run = || {
            yardstick::matmul(level, &a, &panels, (n, n, n), &mut scratch, &mut out);
            black_box(out[0]);
        };
        group.bench_function(level.as_str(), |bench| bench.iter(&mut run));
        let timing = timed(200, &mut run);
        let median = timing.0;
        row(
            &format!("sgemm {n}x{n}x{n}, the encoder's {} tiles", level.as_str()),
            timing,
            &format!("{:.1} GFLOP/s at the median", rate(median) / 1e9),
        );
        println!(
            "yardstick/sgemm{n}/{}: median {:.3} ms, {:.1} GFLOP/s",
            level.as_str(),
            ms(median),
            rate(median) / 1e9
        );
        own.push((level, rate(median)));
    }
    let mut independent = || {
        // SAFETY: `a`, `b` and `out` each hold n x n values, row-major with row stride n and
        // column stride 1, as the pointers and strides passed say; `out` does not alias them.
        unsafe {
            matrixmultiply::sgemm(
                n,
                n,
                n,
                1.0,
                a.as_ptr(),
                n as isize,
                1,
                b.as_ptr(),
                n as isize,
                1,
                0.0,
                out.as_mut_ptr(),
                n as isize,
                1,
            );
        }
        black_box(out[0]);
    };
    group.bench_function("matrixmultiply", |bench| bench.iter(&mut independent));
    group.finish();
    let timing = timed(200, &mut independent);
    let median = timing.0;
    row(
        &format!("sgemm {n}x{n}x{n}, matrixmultiply"),
        timing,
        &format!(
            "{:.1} GFLOP/s at the median (independent yardstick)",
            rate(median) / 1e9
        ),
    );
    println!(
        "yardstick/sgemm{n}/matrixmultiply: median {:.3} ms, {:.1} GFLOP/s",
        ms(median),
        rate(median) / 1e9
    );
    Yardstick {
        own,
        independent: rate(median),
    }
}

/// The bench encoder's operations at `points` points.
fn encoder_flop(points: usize) -> u64 {
    cost::encoder_flop(&cost::CostShape {
        points_per_entity: points / 2,
        knn_k: 16,
        encoder_widths: &WIDTHS,
        shared_width: 256,
        latent_dim: 64,
        ..cost::CostShape::of_task(rafail::TASKS[0])
    })
}

fn encoder_at<const P: usize>(c: &mut Criterion, yardstick: &Yardstick) {
    let layout = EncoderLayout::new(&WIDTHS, 256, 64).unwrap();
    let mut enc = Encoder::<P, 16, 128, 256, 256, 64, ENC>::boxed(layout, 16).unwrap();
    let mut rng = SplitMix64::new(5);
    let weights: Vec<f32> = (0..layout.total).map(|_| 0.2 * rng.next_signed()).collect();
    enc.set_weights(&weights).unwrap();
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
    let cloud: Vec<[f32; PAIR_FEATURES]> = enc.cloud().to_vec();
    let naive = NaiveEncoder {
        layout,
        k: 16,
        weights,
    };
    let flop = encoder_flop(P) as f64;

    let mut group = c.benchmark_group(format!("encoder/{P}pts"));
    let mut medians = Vec::new();
    for level in SimdLevel::ALL {
        if !enc.set_simd_level(level) {
            continue;
        }
        group.bench_function(level.as_str(), |b| b.iter(|| black_box(enc.forward()[0])));
        let (median, p99, worst) = timed(200, || {
            black_box(enc.forward()[0]);
        });
        medians.push((level, median));
        let rate = yardstick.floor_rate(level);
        let floor = flop / rate;
        let share = format!(
            "{:.0}% of the floor throughput (floor {:.3} ms: {:.1} MFLOP at {:.1} GFLOP/s)",
            100.0 * floor / median.as_secs_f64(),
            floor * 1e3,
            flop / 1e6,
            rate / 1e9
        );
        println!(
            "encoder/{P}pts/{}: median {:.3} ms, p99 {:.3} ms, worst {:.3} ms over 200 runs; {share}",
            level.as_str(),
            ms(median),
            ms(p99),
            ms(worst),
        );
        row(
            &format!("encoder, {P} points, {}", level.as_str()),
            (median, p99, worst),
            &share,
        );
    }
    if let (Some((_, portable)), Some((best, fastest))) = (
        medians.iter().find(|(l, _)| *l == SimdLevel::Portable),
        medians.last(),
    ) {
        println!(
            "encoder/{P}pts: portable {:.2}x the {} time",
            portable.as_secs_f64() / fastest.as_secs_f64(),
            best.as_str()
        );
        ROWS.lock().unwrap_or_else(|e| e.into_inner()).push(format!(
            "| encoder, {P} points: portable / {} | {:.2}x | | | median times |",
            best.as_str(),
            portable.as_secs_f64() / fastest.as_secs_f64()
        ));
    }
    group.sample_size(10);
    group.bench_function("naive", |b| b.iter(|| black_box(naive.forward(&cloud)[0])));
    group.finish();
    let naive_timing = timed(5, || {
        black_box(naive.forward(&cloud)[0]);
    });
    let naive_median = naive_timing.0;
    row(
        &format!("encoder, {P} points, naive reference"),
        naive_timing,
        &format!(
            "edge features, full sorts: {:.0}x the fastest level",
            naive_median.as_secs_f64() / medians.last().map_or(naive_median, |m| m.1).as_secs_f64()
        ),
    );
    for (level, median) in medians {
        println!(
            "encoder/{P}pts: naive median {:.1} ms, {:.0}x the {} path",
            ms(naive_median),
            naive_median.as_secs_f64() / median.as_secs_f64(),
            level.as_str()
        );
    }
}

fn encoders(c: &mut Criterion) {
    let yardstick = yardstick(c);
    encoder_at::<256>(c, &yardstick);
    encoder_at::<512>(c, &yardstick);
    write_table();
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    targets = ticks, encoders
}
criterion_main!(benches);
