//! Times `fit` + `score_store` of every baseline for one task on existing stores:
//! `cargo run --release -p rafail-baselines --example measure -- TASK BUNDLE DEMOS ROLLOUTS [--quick]`.
//! The folds are 4 round-robin folds of the successful demonstrations (RAFAIL's default count;
//! pass a training report's folds through the library API for the real ones).

use std::path::Path;
use std::time::Instant;

use firmware_like_runtime::bundle::Bundle;
use rafail_baselines::{BaselineConfig, Folds, fit, score_store};
use rafail_eval::metrics::Confusion;

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 4 {
        return Err("usage: measure TASK BUNDLE DEMOS ROLLOUTS [--quick]".into());
    }
    let task = rafail::task(&args[0]).ok_or("unknown task")?;
    let bytes = std::fs::read(&args[1]).map_err(|e| format!("{}: {e}", args[1]))?;
    let mut bundle = Bundle::from_bytes(&bytes).map_err(|e| format!("{}: {e}", args[1]))?;
    let demos = Path::new(&args[2]);
    let store = rafail_data::EpisodeStore::open_for_task(demos, task).map_err(|e| e.to_string())?;
    // A bundle of another store (say an older run) still gives a useful timing.
    bundle.calibration.data_hash = rafail_train::data::store_hash(&store)?;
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
    let start = Instant::now();
    let fitted = fit(
        task,
        &bundle,
        demos,
        Folds {
            training: &training,
            folds: &folds,
            held_out: None,
        },
        &config,
        &mut |_, _, _| {},
    )?;
    let fit_s = start.elapsed().as_secs_f64();
    let rollouts = Path::new(&args[3]);
    let start = Instant::now();
    let scored = score_store(task, &fitted, rollouts, &mut |_, _, _| {})?;
    let score_s = start.elapsed().as_secs_f64();
    println!("fit {fit_s:.1} s: {:?}", fitted.seconds);
    println!("score {score_s:.1} s: {:?}", scored.seconds);
    let rstore =
        rafail_data::EpisodeStore::open_for_task(rollouts, task).map_err(|e| e.to_string())?;
    let success: Vec<bool> = (0..rstore.len())
        .map(|e| {
            rstore
                .labels(e)
                .map(|l| l.success)
                .map_err(|e| e.to_string())
        })
        .collect::<Result<_, _>>()?;
    for m in &scored.methods {
        let c = Confusion::count(
            success
                .iter()
                .zip(&m.verdicts)
                .map(|(&s, v)| (s, v.predicted_failure)),
        );
        println!("{:28} TPR {:.2} FPR {:.2}", m.name, c.tpr(), c.fpr());
    }
    Ok(())
}
