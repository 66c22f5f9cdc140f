//! Worker threads (`Detector::evaluate_parallel`): reports byte-identical to one thread for 1,
//! 2, 3 and 4 threads over ticks with every relationship observed, some unobserved, stale
//! ticks, a bundle reload and a level change; no allocation on any thread of the process once
//! the pool has started. One test in this binary, because the allocation count covers every
//! thread (the refusals run first, in the same test).

#[path = "../../tests/support/counting_alloc.rs"]
mod counting_alloc;

use firmware_like_runtime::bundle::Bundle;
use firmware_like_runtime::engine::Detector;
use firmware_like_runtime::layout;
use firmware_like_runtime::observation::Observation;
use firmware_like_runtime::synthetic::{self, SceneSpec};
use firmware_like_runtime::tables::{
    Budget, CalibrationRule, Combine, Detection, EntityInfo, EntityKind, GateMode,
    RelationshipInfo, TaskTable, Training,
};
use firmware_like_runtime::{SimdLevel, Slot};

/// Four entities, all six pairs (pouring's shape), at a small budget so that the test is quick.
const E: usize = 4;
const R: usize = 6;
const N: usize = 1024;
const PER_ENTITY: usize = 48;
const P: usize = 2 * PER_ENTITY;
const K: usize = 8;
const WIDTHS: [usize; 2] = [32, 48];
const S: usize = 64;
const L: usize = 32;
const RND_WIDTHS: [usize; 2] = [48, 48];
const AUX_WIDTHS: [usize; 1] = [32];
const ENC: usize = layout::encoder_params(&WIDTHS, S, L);
const RND: usize = layout::rnd_params(L, &RND_WIDTHS, 32, 16);
const AUX: usize = layout::aux_params(E, R, &AUX_WIDTHS);
const WMAX: usize = layout::max(&WIDTHS);
const CAT: usize = layout::sum(&WIDTHS);

type Det = Detector<E, R, N, P, K, WMAX, CAT, S, L, ENC, RND, AUX>;
type Obs = Observation<N, R>;

const fn entity(name: &'static str) -> EntityInfo {
    EntityInfo {
        name,
        prompt: name,
        kind: EntityKind::MovableObject,
    }
}

const fn pair(name: &'static str, a: u8, b: u8) -> RelationshipInfo {
    RelationshipInfo { name, a, b }
}

static TASK: TaskTable = TaskTable {
    name: "fanout",
    description: "six relationships",
    spec_hash: 7,
    rate_hz: 10.0,
    period_ns: 100_000_000,
    entities: &[entity("a"), entity("b"), entity("c"), entity("d")],
    relationships: &[
        pair("a-b", 0, 1),
        pair("a-c", 0, 2),
        pair("a-d", 0, 3),
        pair("b-c", 1, 2),
        pair("b-d", 1, 3),
        pair("c-d", 2, 3),
    ],
    budget: Budget {
        points_per_entity: PER_ENTITY,
        min_points_per_entity: 8,
        observation_points: N,
        knn_k: K,
        encoder_widths: &WIDTHS,
        shared_width: S,
        latent_dim: L,
        rnd_widths: &RND_WIDTHS,
        rnd_output_dim: 32,
        film_width: 16,
        aux_widths: &AUX_WIDTHS,
        deadline_ns: 10_000_000,
    },
    detection: Detection {
        theta_imp: 0.5,
        alpha: 0.1,
        gate_mode: GateMode::Gate,
        persistence_ticks: 2,
        evidence_ticks: 3,
        monotone_progress: true,
        progress_regression: false,
        calibration: CalibrationRule::Detector,
        combine: Combine::Max,
    },
    training: Training {
        progress_tolerance: 0.1,
    },
};

/// The observation of tick `i`: full scenes, scenes with one entity missing (three
/// relationships unobserved), and every fifth tick stale (the previous observation again).
fn observe(obs: &mut Obs, i: u64) {
    if i % 5 == 4 {
        return; // stale: same seq as before
    }
    let spec = SceneSpec {
        importance: if i.is_multiple_of(3) { None } else { Some(0.8) },
        progress: if i.is_multiple_of(2) { None } else { Some(0.4) },
        ..SceneSpec::full(&TASK)
    };
    synthetic::fill(obs, &TASK, &spec, 11, i + 1, i * 100);
    if i % 4 == 1 {
        // Drop entity `c`: relationships a-c, b-c and c-d are unobserved.
        let kept = obs
            .points
            .iter()
            .copied()
            .filter(|p| p.entity != 2)
            .collect::<Vec<_>>();
        obs.clear(i + 1, i * 100);
        for p in kept {
            let _ = obs.push_point(p.xyz, p.entity);
        }
    }
}

fn encoded(det: &Det) -> Vec<u8> {
    let mut buf = [0_u8; 4096];
    det.report()
        .encode(&mut buf)
        .expect("a report fits")
        .to_vec()
}

#[test]
fn workers_give_one_threads_reports_without_allocating() {
    pools_refuse_bad_sizes_and_pins();
    reports_match_one_thread_without_allocating();
}

fn reports_match_one_thread_without_allocating() {
    const TICKS: u64 = 24;
    let bundles = [Bundle::random(&TASK, 3), Bundle::random(&TASK, 4)];
    let run = |threads: Option<usize>| -> (Vec<Vec<u8>>, u64) {
        let mut det = Det::boxed(&TASK).unwrap();
        det.load_bundle(&bundles[0]).unwrap();
        det.set_simd_level(SimdLevel::Portable);
        let mut workers = threads.map(|n| det.start_workers(n, None).unwrap());
        let mut obs = Box::new(Obs::default());
        let mut reports = Vec::with_capacity(TICKS as usize);
        let payloads = [bundles[0].to_bytes(), bundles[1].to_bytes()];
        let mut allocations = 0;
        for i in 0..TICKS {
            if i == TICKS / 2 {
                det.load(&payloads[1]).unwrap(); // workers must pick up the new weights
                det.set_simd_level(SimdLevel::detect()); // and the level
            }
            observe(&mut obs, i);
            let slot = Slot {
                tick: i,
                release_ns: i * 100,
            };
            let ((), n) = counting_alloc::counted_on_every_thread(|| match workers.as_mut() {
                Some(workers) => {
                    det.evaluate_parallel(Some(&obs), slot, workers);
                }
                None => {
                    det.evaluate(Some(&obs), slot);
                }
            });
            allocations += n;
            reports.push(encoded(&det));
        }
        (reports, allocations)
    };
    let (one, _) = run(None);
    let (_, sequential_allocations) = counting_alloc::counted(|| ());
    assert_eq!(sequential_allocations, 0);
    // The reports say something: relationships observed and not, scores that differ.
    assert!(one.windows(2).any(|w| w[0] != w[1]));
    for threads in [1, 2, 3, 4] {
        let (parallel, allocations) = run(Some(threads));
        for (i, (a, b)) in one.iter().zip(&parallel).enumerate() {
            assert_eq!(a, b, "tick {i}: {threads} threads differ from one");
        }
        assert_eq!(
            allocations, 0,
            "{threads} threads: allocations during ticks"
        );
    }
}

fn pools_refuse_bad_sizes_and_pins() {
    use firmware_like_runtime::workers::{MAX_THREADS, WorkersError};
    let det = Det::boxed(&TASK).unwrap();
    assert_eq!(
        det.start_workers(0, None).unwrap_err(),
        WorkersError::Threads(0)
    );
    let too_many = MAX_THREADS + 1;
    assert_eq!(
        det.start_workers(too_many, None).unwrap_err(),
        WorkersError::Threads(too_many)
    );
    assert_eq!(
        det.start_workers(3, Some(&[0, 0])).unwrap_err(),
        WorkersError::PinCount {
            threads: 3,
            cores: 2
        }
    );
    // The calling thread's core first: refused before anything is pinned or started.
    assert_eq!(
        det.start_workers(2, Some(&[1 << 20, 0])).unwrap_err(),
        WorkersError::Pin(1 << 20)
    );
    assert_eq!(det.start_workers(2, None).unwrap().threads(), 2);
}
