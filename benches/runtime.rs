//! Benchmarks of the runtime core (one thread):
//!
//! - `tick/<task>`: one detector tick of each compiled task at its spec budget (the observation
//!   filled to `OBSERVATION_POINTS`, every relationship observed, policy estimates given), with
//!   random weights (timing does not depend on their values);
//! - `encoder/<n>pts/<level>`: the DGCNN encoder alone at widths 64/64/128, k = 16, shared
//!   256, latent 64, for 256 and 512 points, at every instruction-set level this CPU has, and
//!   `encoder/<n>pts/naive`: the naive reference (edge features, full sorts) beside it.
//!
//! Besides criterion's estimates, each benchmark prints the median, p99 and worst of a fixed
//! number of timed runs, and the tick benchmarks the deadline and misses, so the worst case is
//! on record. Setup (allocation, bundle loading, observation generation) is outside the timed
//! loops. Quick run: `cargo bench --bench runtime -- --warm-up-time 1 --measurement-time 3`.

mod common;

use std::hint::black_box;
use std::time::{Duration, Instant};

use common::{ms, timed};
use criterion::{Criterion, criterion_group, criterion_main};
use rafail::runtime::bundle::Bundle;
use rafail::runtime::encoder::Encoder;
use rafail::runtime::layout::{self, EncoderLayout, PAIR_FEATURES};
use rafail::runtime::prng::SplitMix64;
use rafail::runtime::reference::NaiveEncoder;
use rafail::runtime::schedule::DeadlineStats;
use rafail::runtime::synthetic::{self, SceneSpec};
use rafail::runtime::{SimdLevel, Slot};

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
            let (median, p99, worst) = timed(300, || {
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

fn encoder_at<const P: usize>(c: &mut Criterion) {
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
        println!(
            "encoder/{P}pts/{}: median {:.3} ms, p99 {:.3} ms, worst {:.3} ms over 200 runs",
            level.as_str(),
            ms(median),
            ms(p99),
            ms(worst)
        );
    }
    group.sample_size(10);
    group.bench_function("naive", |b| b.iter(|| black_box(naive.forward(&cloud)[0])));
    group.finish();
    let (naive_median, _, _) = timed(5, || {
        black_box(naive.forward(&cloud)[0]);
    });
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
    encoder_at::<256>(c);
    encoder_at::<512>(c);
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    targets = ticks, encoders
}
criterion_main!(benches);
