//! Times `fit` + `score_store` of every baseline for one task, and compares logpO with logpZO:
//! `cargo run --release -p rafail-baselines --example measure -- TASK DIR [--quick]
//! [--hyperparameters]` (every row's hyperparameters and the notes; otherwise only `alpha`).
//!
//! `DIR` holds `demos.zarr`, `rollouts.zarr` and `model.rfb`; missing ones are made: the stores
//! by `rafail_sim` (12 demonstrations and 60 rollouts, seed 7, `rafail demo`'s defaults), the
//! bundle seeded at random with its progress estimator trained on the demonstrations'
//! ground-truth progress (so the Scene triplets' progress bins vary as with a trained bundle).
//! The folds are 4 round-robin folds of the demonstrations (RAFAIL's default count).

use std::path::Path;
use std::time::Instant;

use burn::tensor::Device;
use firmware_like_runtime::bundle::{Bundle, Shapes};
use firmware_like_runtime::tables::TaskTable;
use rafail_baselines::{BaselineConfig, Fitted, Folds, Method, Pool, fit, score_store};
use rafail_data::EpisodeStore;
use rafail_eval::MethodEval;
use rafail_eval::metrics::Confusion;
use rafail_train::data::{EpisodeData, load_episode, store_hash};
use rafail_train::fit::{EstimatorConfig, FrameLabels, train_estimator};

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        return Err("usage: measure TASK DIR [--quick] [--hyperparameters]".into());
    }
    let task = rafail::task(&args[0]).ok_or("unknown task")?;
    let dir = Path::new(&args[1]);
    let demos = dir.join("demos.zarr");
    let rollouts = dir.join("rollouts.zarr");
    if !demos.exists() || !rollouts.exists() {
        let start = Instant::now();
        let counts = rafail_sim::generate::Counts {
            demos: 12,
            rollouts: 60,
            ..Default::default()
        };
        let scenario = rafail_sim::scenario::Scenario::default();
        rafail_sim::generate::generate(task, &scenario, counts, 7, dir, &|| {})
            .map_err(|e| format!("simulate: {e}"))?;
        println!("simulated in {:.1} s", start.elapsed().as_secs_f64());
    }
    let store = EpisodeStore::open_for_task(&demos, task).map_err(|e| e.to_string())?;
    let bundle = bundle(task, &store, &dir.join("model.rfb"))?;
    let training: Vec<usize> = (0..store.len()).collect();
    let k = 4.min(training.len());
    let mut folds = vec![Vec::new(); k];
    for &e in &training {
        folds[e % k].push(e);
    }
    let config = if args.iter().any(|a| a == "--quick") {
        BaselineConfig::quick()
    } else {
        BaselineConfig::default()
    };
    let (start, cpu) = (Instant::now(), cpu_seconds());
    let split = Folds {
        training: &training,
        folds: &folds,
        held_out: None,
    };
    // CPU seconds per stage, taken when the reported stage changes (a stage's first progress
    // report comes after its first unit of work, e.g. the first encoder step, which is counted
    // in the stage before).
    let mut stage_cpu: Vec<(String, f64)> = Vec::new();
    let mut last = cpu;
    let fitted = fit(task, &bundle, &demos, split, &config, &mut |stage, _, _| {
        if stage_cpu.last().is_none_or(|(s, _)| s != stage) {
            let now = cpu_seconds();
            if let Some((_, c)) = stage_cpu.last_mut() {
                *c = now - last;
            }
            last = now;
            stage_cpu.push((stage.to_string(), 0.0));
        }
    })?;
    let (fit_s, fit_cpu) = (start.elapsed().as_secs_f64(), cpu_seconds() - cpu);
    if let Some((_, c)) = stage_cpu.last_mut() {
        *c = cpu_seconds() - last;
    }
    let stage_cpu: Vec<String> = stage_cpu
        .iter()
        .map(|(s, c)| format!("{s} {c:.1}"))
        .collect();
    println!("fit CPU seconds per stage: {}", stage_cpu.join(", "));
    let (start, cpu) = (Instant::now(), cpu_seconds());
    let scored = score_store(task, &fitted, &rollouts, &mut |_, _, _| {})?;
    let (score_s, score_cpu) = (start.elapsed().as_secs_f64(), cpu_seconds() - cpu);
    println!(
        "fit {fit_s:.1} s wall, {fit_cpu:.1} s CPU: {:?}",
        fitted.seconds
    );
    println!(
        "score {score_s:.1} s wall, {score_cpu:.1} s CPU: {:?}",
        scored.seconds
    );
    let rstore = EpisodeStore::open_for_task(&rollouts, task).map_err(|e| e.to_string())?;
    let success: Vec<bool> = (0..rstore.len())
        .map(|e| {
            rstore
                .labels(e)
                .map(|l| l.success)
                .map_err(|e| e.to_string())
        })
        .collect::<Result<_, _>>()?;
    for m in &scored.methods {
        let c = confusion(&success, m);
        let balanced = 0.5 * (c.tpr() + 1.0 - c.fpr());
        println!(
            "{:28} TPR {:.3} FPR {:.3} balanced {:.3}",
            m.name,
            c.tpr(),
            c.fpr(),
            balanced
        );
    }
    let show = args.iter().any(|a| a == "--hyperparameters");
    for m in &scored.methods {
        for (k, v) in &m.hyperparameters {
            if show || k == "alpha" {
                println!("{} | {k}: {v}", m.name);
            }
        }
    }
    if show {
        fitted.notes().iter().for_each(|n| println!("note: {n}"));
    }
    for pool in [Pool::Mean, Pool::Max] {
        compare_flows(&fitted, &scored.methods, pool);
    }
    Ok(())
}

/// CPU seconds (user + system) of this process so far, from `/proc/self/stat` (0 elsewhere):
/// wall-clock stage times are only as good as the machine is idle.
fn cpu_seconds() -> f64 {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return 0.0;
    };
    // Fields after the parenthesised command name: utime and stime are the 12th and 13th.
    let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    // USER_HZ is 100 on Linux.
    (ticks(11) + ticks(12)) / 100.0
}

fn confusion(success: &[bool], m: &MethodEval) -> Confusion {
    Confusion::count(
        success
            .iter()
            .zip(&m.verdicts)
            .map(|(&s, v)| (s, v.predicted_failure)),
    )
}

/// logpO minus half logpZO on the held-out frames is the divergence term (minus a constant):
/// its spread against that of half logpZO says whether it can change a verdict; then the
/// rollouts whose verdict differs between the two rows.
fn compare_flows(fitted: &Fitted, methods: &[MethodEval], pool: Pool) {
    let row = |m: Method| fitted.rows.iter().find(|r| r.method == m).expect("row");
    let (zo, o) = (row(Method::LogpZO(pool)), row(Method::LogpO(pool)));
    let (mut half, mut term) = (Vec::new(), Vec::new());
    for (a, b) in zo.heldout.iter().zip(&o.heldout) {
        for (&x, &y) in a.iter().zip(b) {
            if x.is_finite() && y.is_finite() {
                half.push(f64::from(0.5 * x));
                term.push(f64::from(y - 0.5 * x));
            }
        }
    }
    let stats = |v: &[f64]| {
        let n = v.len().max(1) as f64;
        let mean = v.iter().sum::<f64>() / n;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n).sqrt();
        (mean, sd)
    };
    let (hm, hs) = stats(&half);
    let (tm, ts) = stats(&term);
    let by_name = |name: String| methods.iter().find(|m| m.name == name).expect("row");
    let (vz, vo) = (
        by_name(Method::LogpZO(pool).name()),
        by_name(Method::LogpO(pool).name()),
    );
    let differ = vz
        .verdicts
        .iter()
        .zip(&vo.verdicts)
        .filter(|(a, b)| a.predicted_failure != b.predicted_failure)
        .count();
    let steps_differ = vz
        .verdicts
        .iter()
        .zip(&vo.verdicts)
        .filter(|(a, b)| a.first_alarm_step != b.first_alarm_step)
        .count();
    println!(
        "{pool:?}: held-out frames {}: 0.5 logpZO mean {hm:.3e} sd {hs:.3e}; logpO - 0.5 logpZO \
         (constant - divergence) mean {tm:.3e} sd {ts:.3e}; rollouts with another verdict {differ}, \
         another first alarm step {steps_differ} of {}",
        half.len(),
        vz.verdicts.len()
    );
}

/// The bundle at `path`, or a seeded random one whose estimator is trained on the store's
/// ground-truth labels (written to `path`).
fn bundle(task: &'static TaskTable, store: &EpisodeStore, path: &Path) -> Result<Bundle, String> {
    if path.exists() {
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut bundle = Bundle::from_bytes(&bytes).map_err(|e| format!("{e}"))?;
        bundle.calibration.data_hash = store_hash(store)?;
        return Ok(bundle);
    }
    let demos: Vec<EpisodeData> = (0..store.len())
        .map(|e| load_episode(task, store, e))
        .collect::<Result<_, _>>()?;
    let labels: Vec<FrameLabels> = demos
        .iter()
        .map(|d| FrameLabels {
            progress: d.true_progress.clone().expect("simulated ground truth"),
            importance: d.true_importance.clone().expect("simulated ground truth"),
        })
        .collect();
    let shapes = Shapes::of(task);
    let (estimator, _) = train_estimator(
        &Device::flex(),
        &shapes,
        &demos,
        &labels,
        &EstimatorConfig::default(),
        1,
        &mut |_| {},
    )?;
    let mut bundle = Bundle::random(task, 3);
    let aux = shapes.aux_layout().ok_or("no estimator layout")?;
    let mut params = vec![0.0_f32; aux.total];
    params[aux.mean..aux.mean + aux.inputs].copy_from_slice(&estimator.mean);
    params[aux.std..aux.std + aux.inputs].copy_from_slice(&estimator.std);
    estimator.mlp.export_into(&aux.mlp, &mut params);
    bundle.estimator = params;
    bundle.calibration.data_hash = store_hash(store)?;
    bundle
        .write_file(path)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(bundle)
}
