//! `rafail policy`: the learned point-cloud policy (`rafail_policy`): `train` on a task's
//! demonstrations into a `.rfp` file and a JSON training report; `info` on a policy file.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use rafail_policy::{Demonstrations, Executor, Frame, PolicyConfig, chunk_rmse, file};
use rafail_sim::episode::ChunkPolicy;
use rafail_sim::generate::{PolicyRollouts, StoreStats};

use crate::fail;

/// `rafail policy` subcommands.
#[derive(Debug, Subcommand)]
pub enum PolicyCommand {
    /// Train the flow-matching policy and its importance and progress heads on a
    /// demonstration store; write the policy file and a training report.
    Train(TrainArgs),
    /// Print what a policy file holds (task, sizes, normalisation).
    Info {
        /// The policy file (`.rfp`).
        policy: PathBuf,
    },
}

/// Arguments of `rafail policy train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Demonstration store (zarr) with data/progress and data/importance.
    #[arg(long, required_unless_present = "print_config")]
    data: Option<PathBuf>,
    /// Output policy file (`.rfp`).
    #[arg(long, required_unless_present = "print_config")]
    out: Option<PathBuf>,
    /// Policy configuration (policy.toml); every field is optional, see `--print-config`.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Where to write the training report (default: `<out>.report.json`).
    #[arg(long)]
    report: Option<PathBuf>,
    /// Training steps (overrides the config's `steps`).
    #[arg(long, value_parser = clap::value_parser!(u64).range(0..=10_000_000))]
    steps: Option<u64>,
    /// Seed (overrides the config's `seed`).
    #[arg(long)]
    seed: Option<u64>,
    /// Compute device: `cpu` or, in a build with the `cuda` feature, `cuda` / `cuda:N`.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Closed-loop rollouts from nominal scenes (the demonstrations' placements, no
    /// distractors) run after training, their success rate in the report (0: none). The scenes'
    /// seeds are fixed and apart from any benchmark's.
    #[arg(long, default_value_t = NOMINAL_CHECK_SCENES, value_parser = clap::value_parser!(u64).range(0..=1000))]
    nominal_check: u64,
    /// Print the default configuration as TOML and exit.
    #[arg(long)]
    print_config: bool,
    /// Replace an existing policy file and report.
    #[arg(long)]
    force: bool,
}

/// Runs `rafail policy ...`.
pub fn run(command: &PolicyCommand) -> ExitCode {
    let result = match command {
        PolicyCommand::Train(args) => train(args),
        PolicyCommand::Info { policy } => info(policy),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => fail(&e),
    }
}

fn load_config(path: Option<&Path>) -> Result<PolicyConfig, String> {
    match path {
        Some(path) => {
            let text = crate::input::read_text_bounded(
                path,
                crate::input::MAX_CONFIG_BYTES,
                "policy configuration",
            )?;
            PolicyConfig::from_toml(&text).map_err(|e| format!("{}: {e}", path.display()))
        }
        None => Ok(PolicyConfig::default()),
    }
}

fn train(args: &TrainArgs) -> Result<(), String> {
    let mut config = load_config(args.config.as_deref())?;
    if args.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    let (Some(data), Some(out)) = (&args.data, &args.out) else {
        return Err("--data and --out are required".into());
    };
    if let Some(steps) = args.steps {
        config.steps = steps as usize;
    }
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    config.validate()?;
    let report_path = args
        .report
        .clone()
        .unwrap_or_else(|| out.with_extension("report.json"));
    for path in [out, &report_path] {
        crate::output::check_new_file(path, args.force)?;
    }
    let store = rafail_data::EpisodeStore::open(data).map_err(|e| e.to_string())?;
    let task = store.layout().task.clone();
    let demos = Demonstrations::from_store(&store, &config)?;
    let device = rafail_labelers::device(&args.device)?;
    say_line(&format!(
        "training the {task} policy on {} demonstrations ({} frames), {} steps of {} frames",
        demos.episodes,
        demos.samples.len(),
        config.steps,
        config.batch
    ));
    let bar = ProgressBar::new(config.steps as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>8} [{bar:30}] {pos}/{len} loss {msg} ({elapsed}, eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_prefix("policy");
    let (policy, report) = rafail_policy::train(&task, &demos, &config, &device, &mut |s| {
        bar.set_position(s.step as u64);
        if s.step % 10 == 0 || s.step == s.total {
            bar.set_message(format!("{:.4}", s.loss));
        }
    })?;
    bar.finish_and_clear();
    let rmse = chunk_rmse(&policy, &demos, 10);
    let bytes = file::to_bytes(&policy);
    firmware_like_runtime::files::write_atomically(out, &bytes)
        .map_err(|e| format!("{}: {e}", out.display()))?;
    let nominal = nominal_check(&bytes, &task, args.nominal_check as usize)?;
    let mut json = report_json(&report, rmse, &config)?;
    if let Some(check) = &nominal {
        json["nominal_check"] = serde_json::json!({
            "scenes": check.scenes,
            "successes": check.successes,
            "first_seed": check.first_seed,
            "max_steps": check.max_steps,
            "failures": check.failures,
        });
    }
    write_json(&report_path, &json)?;
    say_line(&format!(
        "trained in {:.0} s: flow loss {:.4} -> {:.4}, head loss {:.4} -> {:.4}; open-loop chunk RMSE on the demonstrations {:.1} cm",
        report.seconds,
        report.flow_loss.0,
        report.flow_loss.1,
        report.head_loss.0,
        report.head_loss.1,
        100.0 * rmse
    ));
    if let Some(check) = &nominal {
        say_line(&format!(
            "closed loop from {} nominal scenes: {} succeeded ({:.0}%)",
            check.scenes,
            check.successes,
            100.0 * check.successes as f64 / check.scenes.max(1) as f64
        ));
    }
    say_line(&format!(
        "policy: {}\nreport: {}",
        out.display(),
        report_path.display()
    ));
    Ok(())
}

/// The policy `rafail demo --policy` trains for each task: the defaults with the run's seed,
/// or with `quick` a network and budget small enough for tests (numbers not meaningful).
pub fn demo_config(quick: bool, seed: u64) -> PolicyConfig {
    let config = PolicyConfig {
        seed,
        ..PolicyConfig::default()
    };
    if !quick {
        return config;
    }
    PolicyConfig {
        points: 64,
        point_widths: vec![16, 32],
        state_widths: vec![16],
        embedding: 32,
        velocity_widths: vec![64],
        batch: 8,
        steps: 300,
        act_samples: 4,
        ..config
    }
}

/// Trains a policy on the demonstrations of `demos` with `config` and writes it to `out` and
/// its training report beside it (`<out>.report.json`, as `rafail policy train` does, without
/// the nominal check: the benchmark's rollouts measure it). Returns the training seconds.
pub fn train_to_file(
    demos: &Path,
    config: &PolicyConfig,
    out: &Path,
    on_step: &mut dyn FnMut(rafail_policy::Step),
) -> Result<f64, String> {
    let store = rafail_data::EpisodeStore::open(demos).map_err(|e| e.to_string())?;
    let task = store.layout().task.clone();
    let demonstrations = Demonstrations::from_store(&store, config)?;
    let (policy, report) =
        rafail_policy::train(&task, &demonstrations, config, &burn_cpu(), on_step)?;
    let rmse = chunk_rmse(&policy, &demonstrations, 10);
    firmware_like_runtime::files::write_atomically(out, &file::to_bytes(&policy))
        .map_err(|e| format!("{}: {e}", out.display()))?;
    write_json(
        &out.with_extension("report.json"),
        &report_json(&report, rmse, config)?,
    )?;
    Ok(report.seconds)
}

/// The training report as JSON, with the open-loop chunk error and the configuration.
fn report_json(
    report: &rafail_policy::TrainingReport,
    rmse: f32,
    config: &PolicyConfig,
) -> Result<serde_json::Value, String> {
    let mut json = serde_json::to_value(report).map_err(|e| e.to_string())?;
    json["chunk_rmse_m"] = serde_json::json!(rmse);
    json["config"] = serde_json::to_value(config).map_err(|e| e.to_string())?;
    Ok(json)
}

fn write_json(path: &Path, json: &serde_json::Value) -> Result<(), String> {
    let text = serde_json::to_string_pretty(json).map_err(|e| e.to_string())?;
    firmware_like_runtime::files::write_atomically(path, text.as_bytes())
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// Frames per policy rollout, `rafail sim --policy`'s default.
pub const DEFAULT_MAX_STEPS: usize = 200;
/// Nominal scenes `rafail policy train` rolls its policy out in by default.
pub const NOMINAL_CHECK_SCENES: u64 = 8;
/// The first seed of those scenes (a constant, so the check compares policies on the same
/// scenes; far from the small seeds benchmarks start from, and every benchmark episode's seed
/// is hashed from its run's seed).
const NOMINAL_CHECK_SEED: u64 = 0x6e6f_6d69_6e61_6c00;

/// What the closed loop from nominal scenes gave (the training report's `nominal_check`).
#[derive(Clone, Debug)]
struct NominalCheck {
    /// Scenes rolled out.
    scenes: usize,
    /// Rollouts the physics monitor called successful.
    successes: usize,
    /// Seed of the first scene (the others follow it).
    first_seed: u64,
    /// Frames per rollout.
    max_steps: usize,
    /// What the monitor said about each failed rollout: its first event.
    failures: Vec<String>,
}

/// Rolls the policy in `bytes` out from `scenes` nominal scenes of `task` (the simulator's
/// demonstration placements, no distractors, the default scenario), in parallel; `None` for 0.
fn nominal_check(bytes: &[u8], task: &str, scenes: usize) -> Result<Option<NominalCheck>, String> {
    use rayon::prelude::*;
    if scenes == 0 {
        return Ok(None);
    }
    let Some(table) = rafail::task(task) else {
        return Err(format!(
            "no compiled task `{task}` to roll the policy out in"
        ));
    };
    let scenario = rafail_sim::scenario::Scenario::default();
    let max_steps = DEFAULT_MAX_STEPS;
    let outcomes: Vec<Result<(bool, Option<String>), String>> = (0..scenes)
        .into_par_iter()
        .map(|i| {
            let seed = NOMINAL_CHECK_SEED + i as u64;
            let policy = file::from_bytes(bytes, "the trained policy", &burn_cpu())?;
            let execute = policy.config.execute;
            let mut driver = Driver {
                executor: Executor::new(policy),
                seed,
            };
            let recording = rafail_sim::episode::EpisodeRunner::new(
                table,
                &scenario,
                rafail_sim::episode::Mode::Demo,
                seed,
            )
            .map_err(|e| e.to_string())?
            .run_policy(&mut driver, execute, max_steps);
            let first_event = recording
                .events
                .first()
                .map(|(step, what)| format!("step {step}: {what}"));
            Ok((
                recording.success,
                (!recording.success).then(|| first_event.unwrap_or_default()),
            ))
        })
        .collect();
    let mut check = NominalCheck {
        scenes,
        successes: 0,
        first_seed: NOMINAL_CHECK_SEED,
        max_steps,
        failures: Vec::new(),
    };
    for outcome in outcomes {
        let (success, failure) = outcome?;
        check.successes += usize::from(success);
        check.failures.extend(failure);
    }
    Ok(Some(check))
}

fn info(path: &Path) -> Result<(), String> {
    let policy = file::load(path, &burn_cpu())?;
    let c = &policy.config;
    let frame = match (c.tcp_frame, c.state_position) {
        (true, false) => "the TCP's frame, no absolute position",
        (true, true) => "the TCP's frame, absolute position in the state",
        _ => "the robot base frame",
    };
    let labels = if policy.entity_classes > 0 {
        format!(", {} segmentation classes per point", policy.entity_classes)
    } else {
        String::new()
    };
    say_line(&format!(
        "{}: {} policy, {} relationships; {} points in {frame}{labels}, chunks of {} steps ({} executed), {} integration steps; point MLP {:?}, state MLP {:?}, embedding {}, velocity {:?}; trained {} steps (seed {})",
        path.display(),
        policy.task,
        policy.relationships,
        c.points,
        c.horizon,
        c.execute,
        c.integration_steps,
        c.point_widths,
        c.state_widths,
        c.embedding,
        c.velocity_widths,
        c.steps,
        c.seed
    ));
    Ok(())
}

fn burn_cpu() -> burn::tensor::Device {
    burn::tensor::Device::flex()
}

fn say_line(text: &str) {
    println!("{text}");
}

/// A policy driving one simulated rollout ([`Executor`]: the mean of the policy's
/// `act_samples` sampled chunks per decision, blended with the previous chunk's plan), the
/// point draw and noise seeded by the rollout's seed and the step.
struct Driver {
    executor: Executor,
    seed: u64,
}

impl Driver {
    /// The seed of frame `step`'s point draw and noise.
    fn seed(&self, step: usize) -> u64 {
        self.seed ^ (step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
    }
}

impl ChunkPolicy for Driver {
    fn chunk(
        &mut self,
        cloud: &[[f32; 3]],
        entities: &[u8],
        state: &[f32; 8],
        step: usize,
    ) -> Vec<[f32; 8]> {
        let frame = Frame {
            cloud,
            entities,
            state,
        };
        let seed = self.seed(step);
        self.executor.next_chunk(frame, seed).0
    }

    /// The heads on the frame's observation with the frame's seed: at a decision frame what
    /// the decision said.
    fn heads(
        &mut self,
        cloud: &[[f32; 3]],
        entities: &[u8],
        state: &[f32; 8],
        step: usize,
    ) -> Option<(Vec<f32>, f32)> {
        let frame = Frame {
            cloud,
            entities,
            state,
        };
        let observed = self.executor.policy.observe(frame, self.seed(step));
        Some((observed.importance, observed.progress))
    }
}

/// What `rafail sim --policy` runs.
#[derive(Debug)]
pub struct PolicySim<'a> {
    /// The policy file.
    pub policy: &'a Path,
    /// Its task.
    pub table: &'static rafail::TaskTable,
    /// The scene's settings.
    pub scenario: &'a rafail_sim::scenario::Scenario,
    /// Rollouts.
    pub count: usize,
    /// Frames per rollout.
    pub max_steps: usize,
    /// Seed of the scenes and of the policy's noise.
    pub seed: u64,
    /// The store written.
    pub out: &'a Path,
}

/// The task of the policy file at `path`.
pub fn policy_task(path: &Path) -> Result<String, String> {
    Ok(file::load(path, &burn_cpu())?.task)
}

/// Closed-loop rollouts of `sim.policy` in `sim.count` scenes of
/// [`rafail_sim::generate::POLICY_MIX`], written to `sim.out`.
pub fn simulate(sim: &PolicySim<'_>, progress: &(dyn Fn() + Sync)) -> Result<StoreStats, String> {
    let bytes =
        crate::input::read_bounded(sim.policy, rafail_policy::file::MAX_FILE_LEN, "policy file")?;
    let name = sim.policy.display().to_string();
    let device = burn_cpu();
    let first = file::from_bytes(&bytes, &name, &device)?;
    if first.task != sim.table.name {
        return Err(format!(
            "{name}: a policy for task `{}`, not `{}`",
            first.task, sim.table.name
        ));
    }
    let execute = first.config.execute;
    let make = |episode: u64| -> Box<dyn ChunkPolicy> {
        let policy = file::from_bytes(&bytes, &name, &device).expect("decoded once already");
        Box::new(Driver {
            executor: Executor::new(policy),
            seed: episode,
        })
    };
    rafail_sim::generate::generate_policy_rollouts(
        sim.table,
        sim.scenario,
        &PolicyRollouts {
            count: sim.count,
            execute,
            max_steps: sim.max_steps,
            heads: true,
            policy: &make,
        },
        sim.seed,
        sim.out,
        progress,
    )
}
