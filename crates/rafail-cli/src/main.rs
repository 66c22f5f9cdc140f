//! `rafail`: the command-line front end of RAFAIL.
//!
//! Subcommands: `tasks` (the tasks compiled into this build), `spec check` (validate spec files
//! with the same rules and messages as the build), `sim` (generate the simulated benchmark),
//! `data inspect` (summarise and draw an episode store), `annotate` (window preferences),
//! `train` (the offline pipeline to a model bundle), `run` (replay a store through the
//! detector, natively or in onnxruntime), `export` (a bundle to ONNX models), `eval` (a bundle on rollouts: the paper's
//! tables), `demo` (all of it on the built-in benchmark), `model random`, `node` (the detector
//! as a zenoh node beside the policy), `replay` (a stored episode published to a node) and
//! `bench` (a timing certificate of one task's detector on this machine).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod annotate;
mod bench;
mod demo;
mod eval;
mod export;
mod finished;
mod input;
mod memory;
mod node;
mod output;
mod pipe;
mod policy;
mod run;
mod sim;
mod stop;
mod tasks;
mod train;

/// Relationship-aware failure detection for robot manipulation.
#[derive(Debug, Parser)]
#[command(name = "rafail", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// List the tasks compiled into this build with their entities, relationships and budgets.
    Tasks {
        /// Show only this task.
        #[arg(long)]
        task: Option<String>,
    },
    /// Work with task spec files.
    Spec {
        #[command(subcommand)]
        command: SpecCommand,
    },
    /// Generate the simulated benchmark: demonstrations and rollouts as zarr episode stores.
    ///
    /// With one task, writes DIR/demos.zarr and DIR/rollouts.zarr; with several (the default is
    /// every compiled task), DIR/<task>/demos.zarr and DIR/<task>/rollouts.zarr.
    Sim(sim::SimArgs),
    /// Draw window pairs from a demonstration store and label which window makes each
    /// relationship more important and which shows further progress (prefs.jsonl).
    Annotate(annotate::AnnotateArgs),
    /// Train the labelers, the relationship encoder, the RND scorers and the estimator on
    /// successful demonstrations, calibrate the thresholds, and write the model bundle and a
    /// training report.
    Train(train::TrainArgs),
    /// Replay stored episodes through the detector (logical clock at the task rate) and print
    /// per-tick reports and each episode's verdict.
    Run(run::RunArgs),
    /// Export a model bundle to ONNX: encoder.onnx, rnd_<relationship>.onnx per relationship,
    /// aux.onnx and manifest.json in DIR.
    Export(export::ExportArgs),
    /// Evaluate a bundle on a rollout store: per-episode verdicts, the paper's metrics (Acc.,
    /// TPR, FPR, delay, attribution) for RAFAIL and its ablations, plots, report.md.
    Eval(eval::EvalArgs),
    /// The main job on the built-in default: simulate the benchmark for every compiled task,
    /// train, export to ONNX, evaluate, print the overall table (`--quick` for a short run).
    Demo(demo::DemoArgs),
    /// Run the detector as a zenoh node beside the policy: observations in on
    /// rafail/<robot>/<task>/obs, a tick report every period on .../report, the episode's
    /// alarm on .../alarm, episode start/reset on .../control.
    Node(node::NodeArgs),
    /// Publish a stored episode as live observations at the task's rate to a running node and
    /// print the node's verdict (as `rafail run` words it).
    Replay(node::ReplayArgs),
    /// A timing certificate: run one task's detector on worst-case observations and report
    /// p50, p99, p99.9 and the maximum tick time against its deadline, with the margin and a
    /// verdict (also as JSON). Exit status 1 when the worst tick missed the deadline.
    Bench(bench::BenchArgs),
    /// The learned point-cloud policy (flow matching, with importance and progress heads).
    Policy {
        #[command(subcommand)]
        command: policy::PolicyCommand,
    },
    /// Model bundles.
    Model {
        #[command(subcommand)]
        command: ModelCommand,
    },
    /// Work with episode stores.
    Data {
        #[command(subcommand)]
        command: DataCommand,
    },
}

#[derive(Debug, Subcommand)]
enum ModelCommand {
    /// Write a bundle with seeded random, untrained weights (to try `rafail run` before training).
    Random {
        /// Task (compiled) the bundle is for.
        #[arg(long)]
        task: String,
        /// Seed of the weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output file.
        #[arg(long)]
        out: PathBuf,
        /// Replace an existing file.
        #[arg(long)]
        force: bool,
    },
}

#[derive(Debug, Subcommand)]
enum DataCommand {
    /// Print episodes, lengths, success rate, failure steps and points per entity of a store.
    Inspect {
        /// The store (a zarr v2 or v3 directory).
        store: PathBuf,
        /// Validate against this compiled task's spec (entity names mapped by name).
        #[arg(long)]
        task: Option<String>,
        /// Draw one frame's point cloud coloured by entity (and its RGB image) to this PNG.
        #[arg(long)]
        png: Option<PathBuf>,
        /// Episode of the frame to draw.
        #[arg(long, default_value_t = 0)]
        episode: usize,
        /// Step of the frame to draw.
        #[arg(long, default_value_t = 0)]
        step: usize,
    },
}

#[derive(Debug, Subcommand)]
enum SpecCommand {
    /// Validate spec files; prints the errors a build with them would print, exits 1 on any.
    Check {
        /// Spec files (`task-specs/*.toml`). Task names must be unique across them.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Also check each task's predicted worst tick against its deadline on the machine
        /// this file describes (from `rafail bench --calibrate`), as `RAFAIL_MACHINE` makes the
        /// build do.
        #[arg(long)]
        machine: Option<PathBuf>,
    },
}

/// Prints `error: <message>` to stderr; the exit status of a failed command.
pub(crate) fn fail(message: &str) -> ExitCode {
    eprintln!("error: {message}");
    ExitCode::FAILURE
}

/// The most threads any command starts (`--threads`).
pub(crate) const MAX_THREADS: usize = 256;

/// A count flag's parser: `0..=max`, with clap's message naming the range.
pub(crate) fn count(max: usize) -> clap::builder::RangedU64ValueParser<usize> {
    count_from(0, max)
}

/// A count flag's parser: `min..=max`.
pub(crate) fn count_from(min: usize, max: usize) -> clap::builder::RangedU64ValueParser<usize> {
    clap::builder::RangedU64ValueParser::new().range(min as u64..=max as u64)
}

fn main() -> ExitCode {
    memory::keep_freed_memory();
    let cli = Cli::parse();
    if !matches!(cli.command, Command::Node(_) | Command::Replay(_)) {
        pipe::end_quietly_on_closed_stdout();
    }
    match cli.command {
        Command::Tasks { task } => tasks::list(task.as_deref()),
        Command::Spec {
            command: SpecCommand::Check { files, machine },
        } => tasks::check_specs(&files, machine.as_deref()),
        Command::Sim(args) => sim::run(args),
        Command::Annotate(args) => annotate::run(&args),
        Command::Train(args) => train::run(&args),
        Command::Run(args) => run::run(&args),
        Command::Export(args) => export::run(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Demo(args) => demo::run(&args),
        Command::Node(args) => node::run_node(&args),
        Command::Replay(args) => node::run_replay(&args),
        Command::Bench(args) => bench::run(&args),
        Command::Policy { command } => policy::run(&command),
        Command::Model {
            command:
                ModelCommand::Random {
                    task,
                    seed,
                    out,
                    force,
                },
        } => run::random_model(&task, seed, &out, force),
        Command::Data {
            command:
                DataCommand::Inspect {
                    store,
                    task,
                    png,
                    episode,
                    step,
                },
        } => sim::inspect(&store, task.as_deref(), png.as_deref(), episode, step),
    }
}
