//! Where a policy grasps, beside the demonstration of the same scene: for a few nominal
//! pickplace scenes, the step and TCP position where the scripted demonstration closes the
//! gripper, and where the policy (in the loop, `EpisodeRunner::run_policy`) closes it and what
//! the physics monitor said. The diagnosis behind docs/results.md's issue-21 table:
//! `cargo run --release -p rafail-policy --example closed_loop -- POLICY.rfp [SCENES] [EXECUTE] [SAMPLES] [BLEND]`
//! (EXECUTE: actions per decision, SAMPLES: chunks averaged per decision, BLEND: 1 or 0,
//! whether chunks are blended; each defaults to the policy's own setting).

use burn::tensor::Device;
use rafail_policy::{Executor, Frame, file};
use rafail_sim::episode::{ChunkPolicy, EpisodeRunner, Mode};

/// The policy in the loop, its chunks as `rafail sim --policy` executes them.
struct Driver(Executor);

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
        self.0.next_chunk(frame, step as u64).0
    }
}

/// Where the gripper first closes in a recording: the step, the TCP position, its yaw (degrees)
/// and the centroid of the object's visible points at that step (entity 1, the task's object),
/// which says whether the fingers pushed the object away before closing.
fn first_close(r: &rafail_sim::episode::Recording) -> Option<String> {
    let i = r.state.iter().position(|s| s[7] > 0.5)?;
    let s = r.state[i];
    let yaw = 2.0 * s[5].atan2(s[6]).to_degrees();
    let per_frame = r.point_cloud.len() / r.steps.max(1);
    let frame = i * per_frame..(i + 1) * per_frame;
    let (mut sum, mut n) = ([0.0f32; 3], 0);
    for (p, &e) in r.point_cloud[frame.clone()]
        .iter()
        .zip(&r.point_entity[frame])
    {
        if e == 1 {
            (0..3).for_each(|k| sum[k] += p[k]);
            n += 1;
        }
    }
    let c = sum.map(|v| v / n.max(1) as f32);
    Some(format!(
        "step {i} tcp [{:.3}, {:.3}, {:.3}] yaw {yaw:.0} object [{:.3}, {:.3}, {:.3}]",
        s[0], s[1], s[2], c[0], c[1], c[2]
    ))
}

fn main() {
    let mut args = std::env::args().skip(1);
    let Some(path) = args.next() else {
        eprintln!("usage: closed_loop POLICY.rfp [SCENES] [EXECUTE] [SAMPLES] [BLEND]");
        std::process::exit(2);
    };
    let scenes: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(3);
    let execute: Option<usize> = args.next().and_then(|s| s.parse().ok());
    let samples: Option<usize> = args.next().and_then(|s| s.parse().ok());
    let blend: Option<bool> = args.next().map(|s| s == "1" || s == "true");
    let device = Device::flex();
    let load = || match file::load(std::path::Path::new(&path), &device) {
        Ok(policy) => policy,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    let driver = || {
        let mut policy = load();
        if let Some(samples) = samples {
            policy.config.act_samples = samples.max(1);
        }
        if let Some(blend) = blend {
            policy.config.blend_chunks = blend;
        }
        Driver(Executor::new(policy))
    };
    let table = rafail::task(&load().task).expect("a compiled task");
    let scenario = rafail_sim::scenario::Scenario::default();
    for scene in 0..scenes {
        let seed = 1000 + scene;
        let demo = EpisodeRunner::new(table, &scenario, Mode::Demo, seed)
            .expect("a simulated task")
            .run();
        let rollout = EpisodeRunner::new(table, &scenario, Mode::Demo, seed)
            .expect("a simulated task")
            .run_policy(&mut driver(), execute.unwrap_or(load().config.execute), 200);
        println!(
            "scene {scene}: demonstration closes at {:?}\n         policy closes at {:?}, success {}, events {:?}",
            first_close(&demo),
            first_close(&rollout),
            rollout.success,
            rollout.events
        );
    }
}
