//! Demonstrations and rollouts of one task, simulated in parallel and written in order.
//!
//! Every episode has its own seed derived from (run seed, task, demo/rollout, index), so the
//! result does not depend on the number of threads or on scheduling: same seed, same bytes.
//! Episodes are simulated in batches (rayon) and appended to the store in index order, which
//! bounds memory to one batch.

use std::path::Path;

use rayon::prelude::*;

use rafail::TaskTable;
use rafail_data::{Episode, StoreLayout, StoreWriter, ZarrFormat};

use crate::episode::{EpisodeRunner, Mode, Recording};
use crate::scenario::Scenario;

/// How many episodes to make.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Counts {
    /// Successful demonstrations.
    pub demos: usize,
    /// Rollouts with induced variations.
    pub rollouts: usize,
}

/// Demonstration attempts before giving up on one demonstration slot.
const DEMO_ATTEMPTS: u64 = 25;

/// What one store holds, for the summary line.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StoreStats {
    /// Episodes written.
    pub episodes: usize,
    /// Successful episodes.
    pub successes: usize,
    /// Frames written.
    pub frames: usize,
    /// Rollout modes and how many of each failed, `(mode, count, failures)`.
    pub modes: Vec<(&'static str, usize, usize)>,
    /// Demonstration attempts that failed and were redrawn.
    pub demo_retries: usize,
}

/// SplitMix64 finaliser: decorrelates neighbouring seeds.
fn mix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

/// The seed of one episode.
pub fn episode_seed(seed: u64, task: &str, rollout: bool, index: usize, attempt: u64) -> u64 {
    let task_hash = task.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3)
    });
    mix(mix(mix(seed ^ task_hash) ^ (u64::from(rollout) << 40 | index as u64)) ^ attempt)
}

/// The store layout the simulator writes for `table`.
pub fn layout(table: &TaskTable, scenario: &Scenario) -> StoreLayout {
    let camera = &scenario.camera;
    StoreLayout {
        task: table.name.to_owned(),
        entities: table.entities.iter().map(|e| e.name.to_owned()).collect(),
        relationships: table.relationships.len(),
        fps: scenario.physics.control_hz,
        points_per_frame: scenario.sampling.points_per_frame,
        image_hw: Some((camera.rgb_height, camera.rgb_width)),
        depth_hw: camera.store_depth.then_some((camera.height, camera.width)),
        ground_truth: true,
        zarr_format: ZarrFormat::V3,
    }
}

fn to_episode(recording: Recording) -> Episode {
    Episode {
        steps: recording.steps,
        point_cloud: recording.point_cloud,
        point_entity: recording.point_entity,
        state: recording.state,
        img: Some(recording.img),
        depth: recording.depth,
        success: recording.success,
        failure_step: recording.failure_step,
        failure_relationship: recording.failure_relationship,
        progress: Some(recording.progress),
        importance: Some(recording.importance),
    }
}

/// One successful demonstration for slot `index` (redrawn until the physics succeeds).
fn demonstration(
    table: &TaskTable,
    scenario: &Scenario,
    seed: u64,
    index: usize,
) -> Result<(Recording, usize), String> {
    for attempt in 0..DEMO_ATTEMPTS {
        let runner = EpisodeRunner::new(
            table,
            scenario,
            Mode::Demo,
            episode_seed(seed, table.name, false, index, attempt),
        )?;
        let recording = runner.run();
        if recording.success {
            return Ok((recording, attempt as usize));
        }
    }
    Err(format!(
        "{}: demonstration {index} failed {DEMO_ATTEMPTS} times in a row; the scenario's nominal regions or controller settings make the task infeasible",
        table.name
    ))
}

fn rollout(
    table: &TaskTable,
    scenario: &Scenario,
    seed: u64,
    index: usize,
) -> Result<Recording, String> {
    use rand::SeedableRng;
    let episode = episode_seed(seed, table.name, true, index, 0);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(episode ^ 0x5eed);
    let task = crate::episode::SimTask::from_name(table.name)
        .ok_or_else(|| format!("no simulated scene for task `{}`", table.name))?;
    let mode = Mode::draw(task, scenario, &mut rng);
    Ok(EpisodeRunner::new(table, scenario, mode, episode)?.run())
}

/// Writes `count` episodes made by `make(index)` to `path`, calling `progress` once per episode.
fn write_store(
    path: &Path,
    table: &TaskTable,
    scenario: &Scenario,
    count: usize,
    make: &(dyn Fn(usize) -> Result<(Recording, usize), String> + Sync),
    progress: &(dyn Fn() + Sync),
) -> Result<StoreStats, String> {
    // A fresh directory: chunks left by an earlier, longer run would survive otherwise.
    if path.exists() {
        std::fs::remove_dir_all(path)
            .map_err(|e| format!("{}: cannot replace: {e}", path.display()))?;
    }
    let mut writer = StoreWriter::create(path, layout(table, scenario))
        .map_err(|e| format!("{}: {e}", path.display()))?;
    let mut stats = StoreStats::default();
    // Large enough batches that stragglers do not idle the other threads.
    let batch = (rayon::current_num_threads() * 8).max(1);
    for start in (0..count).step_by(batch) {
        let results: Vec<Result<(Recording, usize), String>> = (start..(start + batch).min(count))
            .into_par_iter()
            .map(|index| {
                let result = make(index);
                progress();
                result
            })
            .collect();
        for result in results {
            let (recording, retries) = result?;
            stats.episodes += 1;
            stats.successes += usize::from(recording.success);
            stats.frames += recording.steps;
            stats.demo_retries += retries;
            let mode = recording.mode.as_str();
            match stats.modes.iter_mut().find(|(m, _, _)| *m == mode) {
                Some(entry) => {
                    entry.1 += 1;
                    entry.2 += usize::from(!recording.success);
                }
                None => stats.modes.push((mode, 1, usize::from(!recording.success))),
            }
            writer
                .append(&to_episode(recording))
                .map_err(|e| format!("{}: {e}", path.display()))?;
        }
    }
    writer
        .finish()
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(stats)
}

/// Simulates `counts` episodes of `table` and writes `out/demos.zarr` and `out/rollouts.zarr`.
pub fn generate(
    table: &TaskTable,
    scenario: &Scenario,
    counts: Counts,
    seed: u64,
    out: &Path,
    progress: &(dyn Fn() + Sync),
) -> Result<(StoreStats, StoreStats), String> {
    scenario.validate()?;
    crate::episode::SimTask::from_name(table.name).ok_or_else(|| {
        format!(
            "no simulated scene for task `{}` (simulated: pickplace, pouring, uprighting)",
            table.name
        )
    })?;
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let demos = write_store(
        &out.join("demos.zarr"),
        table,
        scenario,
        counts.demos,
        &|index| demonstration(table, scenario, seed, index),
        progress,
    )?;
    let rollouts = write_store(
        &out.join("rollouts.zarr"),
        table,
        scenario,
        counts.rollouts,
        &|index| rollout(table, scenario, seed, index).map(|r| (r, 0)),
        progress,
    )?;
    Ok((demos, rollouts))
}
