//! `rafail sim` (generate the simulated benchmark) and `rafail data inspect` (look at a store).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use crate::fail;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use rafail::TaskTable;
use rafail_sim::generate::{Counts, StoreStats, generate};
use rafail_sim::scenario::Scenario;

/// Options of `rafail sim`.
#[derive(Debug, clap::Args)]
pub struct SimArgs {
    /// Task(s) to simulate: names, comma-separated or repeated, or `all`.
    #[arg(long = "task", default_value = "all")]
    pub tasks: Vec<String>,
    /// Successful demonstrations per task (0 to 10000).
    #[arg(long, default_value_t = 12, allow_negative_numbers = true, value_parser = bounded_count(0, MAX_EPISODES))]
    pub demos: usize,
    /// Rollouts with induced variations per task (0 to 10000).
    #[arg(long, default_value_t = 60, allow_negative_numbers = true, value_parser = bounded_count(0, MAX_EPISODES))]
    pub rollouts: usize,
    /// Extra demonstrations per task in `fresh-demos.zarr`, drawn like `demos.zarr`'s from
    /// disjoint seeds: never for training or calibration, they measure the detector's
    /// false-alarm rate (0: no such store; at most 10000).
    #[arg(long, default_value_t = 0, allow_negative_numbers = true, value_parser = bounded_count(0, MAX_EPISODES))]
    pub fresh_demos: usize,
    /// Seed of the whole run; same seed, same bytes.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Output directory.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Scenario file (TOML) with variation parameters; missing fields take the defaults.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Print the scenario (the default one, or --scenario's) as TOML and exit.
    #[arg(long)]
    pub print_scenario: bool,
    /// Replace existing stores of this command's (demos.zarr, rollouts.zarr, fresh-demos.zarr
    /// in the output directory); nothing else there is touched.
    #[arg(long)]
    pub force: bool,
    /// Worker threads (default: all cores; 1 to 256).
    #[arg(long, allow_negative_numbers = true, value_parser = bounded_count(1, crate::MAX_THREADS))]
    pub threads: Option<usize>,
    /// Closed-loop rollouts of this learned policy (`rafail policy train`) instead of the
    /// scripted benchmark: `--rollouts` scenes (nominal, distractors and mild shifts, outside
    /// the demonstration region), every failure the policy's own; writes DIR/rollouts.zarr only.
    #[arg(long)]
    pub policy: Option<PathBuf>,
    /// Frames per policy rollout (with --policy; 1 to 2000).
    #[arg(long, default_value_t = crate::policy::DEFAULT_MAX_STEPS, allow_negative_numbers = true, value_parser = bounded_count(1, 2000))]
    pub max_steps: usize,
}

/// The most episodes of one kind `rafail sim` writes per task (the frozen benchmark uses 120;
/// 10000 rollouts of a task are about 15 GB of store).
pub(crate) const MAX_EPISODES: usize = 10_000;

/// A count flag's parser, `min..=max`: `crate::count_from`'s, with the range named for a
/// negative number too (the unsigned parser alone answers `-1` with "invalid digit found in
/// string"). Such a flag also needs `allow_negative_numbers = true`, or clap takes `-1` for an
/// unknown flag.
#[derive(Debug, Clone, Copy)]
pub(crate) struct BoundedCount {
    min: usize,
    max: usize,
}

/// [`BoundedCount`] for `min..=max`.
pub(crate) const fn bounded_count(min: usize, max: usize) -> BoundedCount {
    BoundedCount { min, max }
}

impl clap::builder::TypedValueParser for BoundedCount {
    type Value = usize;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &std::ffi::OsStr,
    ) -> Result<usize, clap::Error> {
        let (min, max) = (self.min, self.max);
        if let Some(text) = value.to_str().map(str::trim)
            && text.starts_with('-')
        {
            let flag = arg.map_or_else(|| "the count".to_string(), |a| format!("'{a}'"));
            return Err(clap::Error::raw(
                clap::error::ErrorKind::ValueValidation,
                format!("invalid value '{text}' for {flag}: {text} is not in {min}..={max}\n"),
            )
            .with_cmd(cmd));
        }
        if min == 0 {
            crate::count(max).parse_ref(cmd, arg, value)
        } else {
            crate::count_from(min, max).parse_ref(cmd, arg, value)
        }
    }
}

fn load_scenario(path: Option<&Path>) -> Result<Scenario, String> {
    match path {
        None => Ok(Scenario::default()),
        Some(path) => {
            let text = crate::input::read_text_bounded(
                path,
                crate::input::MAX_CONFIG_BYTES,
                "scenario file",
            )?;
            Scenario::from_toml(&text).map_err(|e| format!("{}: {e}", path.display()))
        }
    }
}

fn resolve_tasks(names: &[String]) -> Result<Vec<&'static TaskTable>, String> {
    let compiled: Vec<&str> = rafail::TASKS.iter().map(|t| t.name).collect();
    let names: Vec<&str> = names
        .iter()
        .flat_map(|n| n.split(','))
        .map(str::trim)
        .filter(|n| !n.is_empty())
        .collect();
    if names.is_empty() || names == ["all"] {
        return Ok(rafail::TASKS.to_vec());
    }
    names
        .iter()
        .map(|name| {
            rafail::task(name).ok_or_else(|| {
                format!(
                    "task `{name}` is not compiled into this build (compiled: {})",
                    compiled.join(", ")
                )
            })
        })
        .collect()
}

pub(crate) fn describe(stats: &StoreStats) -> String {
    let modes: Vec<String> = stats
        .modes
        .iter()
        .map(|(mode, n, failed)| format!("{mode} {failed}/{n} failed"))
        .collect();
    let retries = if stats.demo_retries > 0 {
        format!(
            ", {} failed demonstration attempts redrawn",
            stats.demo_retries
        )
    } else {
        String::new()
    };
    format!(
        "{} episodes, {} frames, {} successful ({:.0}%){retries}{}",
        stats.episodes,
        stats.frames,
        stats.successes,
        100.0 * stats.successes as f64 / stats.episodes.max(1) as f64,
        if stats.modes.len() > 1 || stats.modes.first().is_some_and(|m| m.0 != "demo") {
            format!("; {}", modes.join(", "))
        } else {
            String::new()
        }
    )
}

/// Runs `rafail sim`.
pub fn run(args: SimArgs) -> ExitCode {
    let scenario = match load_scenario(args.scenario.as_deref()) {
        Ok(scenario) => scenario,
        Err(e) => return fail(&e),
    };
    if args.print_scenario {
        print!("{}", scenario.to_toml());
        return ExitCode::SUCCESS;
    }
    let Some(out) = args.out.clone() else {
        return fail("--out DIR is required (or --print-scenario)");
    };
    let tasks = match resolve_tasks(&args.tasks) {
        Ok(tasks) => tasks,
        Err(e) => return fail(&e),
    };
    if let Some(threads) = args.threads
        && let Err(e) = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build_global()
    {
        return fail(&format!("cannot set up {threads} threads: {e}"));
    }
    if let Some(policy) = &args.policy {
        return run_policy(&args, policy, &scenario, &out, &tasks);
    }
    let counts = Counts {
        demos: args.demos,
        rollouts: args.rollouts,
        fresh_demos: args.fresh_demos,
    };
    let per_task = counts.demos + counts.rollouts + counts.fresh_demos;
    let bar = ProgressBar::new((tasks.len() * per_task) as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:12} [{bar:30}] {pos}/{len} episodes  {elapsed_precise} (eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    let single = tasks.len() == 1;
    let dirs: Vec<PathBuf> = tasks
        .iter()
        .map(|t| {
            if single {
                out.clone()
            } else {
                out.join(t.name)
            }
        })
        .collect();
    // Before the simulation: no store is replaced without --force, and the output is writable.
    for dir in &dirs {
        let stores = ["demos.zarr", "rollouts.zarr", "fresh-demos.zarr"].map(|s| dir.join(s));
        let check = stores
            .iter()
            .try_for_each(|store| crate::output::refuse_existing(store, args.force))
            .and_then(|()| crate::output::ensure_writable_dir(dir));
        if let Err(e) = check {
            return fail(&e);
        }
    }
    let started = Instant::now();
    for (table, dir) in tasks.into_iter().zip(dirs) {
        bar.set_message(table.name);
        // One task: DIR/demos.zarr; several: DIR/<task>/demos.zarr.
        match generate(table, &scenario, counts, args.seed, &dir, &|| bar.inc(1)) {
            Ok(generated) => {
                let stores = [
                    ("demos", Some(&generated.demos)),
                    ("rollouts", Some(&generated.rollouts)),
                    ("fresh-demos", generated.fresh_demos.as_ref()),
                ];
                for (store, stats) in stores
                    .into_iter()
                    .filter_map(|(store, stats)| Some((store, stats?)))
                {
                    let line = format!(
                        "{}: {}/{store}.zarr: {}",
                        table.name,
                        dir.display(),
                        describe(stats)
                    );
                    // A hidden bar (output not a terminal) drops println: print directly then.
                    if bar.is_hidden() {
                        println!("{line}");
                    } else {
                        bar.println(line);
                    }
                }
            }
            Err(e) => {
                bar.abandon();
                return fail(&e);
            }
        }
    }
    bar.finish_and_clear();
    println!(
        "generated in {:.1} s with {} threads",
        started.elapsed().as_secs_f64(),
        rayon::current_num_threads()
    );
    ExitCode::SUCCESS
}

/// Runs `rafail data inspect`.
pub fn inspect(
    store: &Path,
    task: Option<&str>,
    png: Option<&Path>,
    episode: usize,
    step: usize,
) -> ExitCode {
    // Implausible values become warning lines of the summary instead of stopping at the first.
    let opened = match task {
        Some(name) => match rafail::task(name) {
            Some(table) => rafail_data::EpisodeStore::open_for_inspection(store, Some(table)),
            None => return fail(&format!("task `{name}` is not compiled into this build")),
        },
        None => rafail_data::EpisodeStore::open_for_inspection(store, None),
    };
    let store_data = match opened {
        Ok(store) => store,
        Err(e) => return fail(&e.to_string()),
    };
    print!("{}", store_data.summary());
    if let Some(png) = png {
        if let Err(e) = rafail_data::render_frame_png(&store_data, episode, step, png) {
            return fail(&e.to_string());
        }
        println!("wrote {} (episode {episode}, step {step})", png.display());
    }
    ExitCode::SUCCESS
}

/// `rafail sim --policy`: closed-loop rollouts of a learned policy.
fn run_policy(
    args: &SimArgs,
    policy: &Path,
    scenario: &Scenario,
    out: &Path,
    tasks: &[&'static TaskTable],
) -> ExitCode {
    let task = match crate::policy::policy_task(policy) {
        Ok(task) => task,
        Err(e) => return fail(&e),
    };
    let Some(table) = rafail::task(&task) else {
        return fail(&format!(
            "{}: a policy for task `{task}`, which this build does not compile",
            policy.display()
        ));
    };
    let explicit = args.tasks.iter().any(|t| t != "all");
    if explicit && tasks != [table] {
        return fail(&format!(
            "{}: a policy for task `{task}`; --task names another (leave --task out)",
            policy.display()
        ));
    }
    let store = out.join("rollouts.zarr");
    if let Err(e) = crate::output::refuse_existing(&store, args.force)
        .and_then(|()| crate::output::ensure_writable_dir(out))
    {
        return fail(&e);
    }
    let bar = ProgressBar::new(args.rollouts as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:12} [{bar:30}] {pos}/{len} rollouts  {elapsed_precise} (eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_message(table.name);
    let started = Instant::now();
    let sim = crate::policy::PolicySim {
        policy,
        table,
        scenario,
        count: args.rollouts,
        max_steps: args.max_steps,
        seed: args.seed,
        out: &store,
    };
    match crate::policy::simulate(&sim, &|| bar.inc(1)) {
        Ok(stats) => {
            bar.finish_and_clear();
            println!(
                "{}: {} (policy {}): {}",
                table.name,
                store.display(),
                policy.display(),
                describe(&stats)
            );
            println!(
                "simulated in {:.1} s with {} threads",
                started.elapsed().as_secs_f64(),
                rayon::current_num_threads()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            bar.abandon();
            fail(&e)
        }
    }
}
