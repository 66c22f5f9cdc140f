//! `rafail`: the command-line front end of RAFAIL.
//!
//! Subcommands so far: `tasks` (the tasks compiled into this build) and `spec check` (validate
//! spec files with the same rules and messages as the build). Later work adds simulation,
//! training, export, replay and the deployment node.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

mod tasks;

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
}

#[derive(Debug, Subcommand)]
enum SpecCommand {
    /// Validate spec files; prints the errors a build with them would print, exits 1 on any.
    Check {
        /// Spec files (`task-specs/*.toml`). Task names must be unique across them.
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Tasks { task } => tasks::list(task.as_deref()),
        Command::Spec {
            command: SpecCommand::Check { files },
        } => tasks::check_specs(&files),
    }
}
