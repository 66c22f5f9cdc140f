//! How far a policy's chunks are from the demonstration it was trained on, frame by frame: for
//! every `EVERY`-th frame of one demonstration, `SAMPLES` chunks sampled at that frame, the
//! error of their mean at the last executed step (the policy's `execute`) against the
//! demonstrated state there, and their spread (RMS distance of the samples to their mean). A
//! mean near the demonstration with a wide spread says the flow has not concentrated; a mean
//! off the demonstration says the network has not fitted it.
//! `cargo run --release -p rafail-policy --example open_loop -- POLICY.rfp DEMOS.zarr [EPISODE] [SAMPLES] [EVERY]`

use burn::tensor::Device;
use rafail_data::EpisodeStore;
use rafail_policy::{Demonstrations, Frame, file};

fn arg<T: std::str::FromStr>(args: &[String], i: usize, default: T) -> T {
    args.get(i).and_then(|s| s.parse().ok()).unwrap_or(default)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        eprintln!("usage: open_loop POLICY.rfp DEMOS.zarr [EPISODE] [SAMPLES] [EVERY]");
        std::process::exit(2);
    }
    let device = Device::flex();
    let fail = |e: String| -> ! {
        eprintln!("error: {e}");
        std::process::exit(1);
    };
    let policy = file::load(std::path::Path::new(&args[0]), &device).unwrap_or_else(|e| fail(e));
    let store =
        EpisodeStore::open(std::path::Path::new(&args[1])).unwrap_or_else(|e| fail(e.to_string()));
    let (episode, samples, every): (usize, usize, usize) =
        (arg(&args, 2, 0), arg(&args, 3, 16), arg(&args, 4, 4));
    let demos = Demonstrations::from_store(&store, &policy.config).unwrap_or_else(|e| fail(e));
    // The frames of the episode-th demonstration (successful episodes, in store order).
    let mut start = 0;
    for e in 0..episode {
        start += store.episode_range(e).len();
    }
    let frames = store.episode_range(episode).len();
    let k = policy.config.execute - 1;
    let (mut error_sq, mut spread_sq, mut n) = (0.0f64, 0.0f64, 0usize);
    for t in (0..frames).step_by(every.max(1)) {
        let s = &demos.samples[start + t];
        let frame = Frame {
            cloud: &s.points,
            entities: &s.entities,
            state: &s.state,
        };
        let decision = policy.decide(frame, samples, t as u64);
        let at: Vec<[f32; 3]> = decision
            .chunks
            .iter()
            .map(|c| [c[k][0], c[k][1], c[k][2]])
            .collect();
        let mean: [f32; 3] =
            std::array::from_fn(|i| at.iter().map(|p| p[i]).sum::<f32>() / at.len() as f32);
        let target = s.chunk[k];
        let error: f32 = (0..3)
            .map(|i| (mean[i] - target[i]).powi(2))
            .sum::<f32>()
            .sqrt();
        let spread: f32 = (at
            .iter()
            .map(|p| (0..3).map(|i| (p[i] - mean[i]).powi(2)).sum::<f32>())
            .sum::<f32>()
            / at.len() as f32)
            .sqrt();
        error_sq += f64::from(error).powi(2);
        spread_sq += f64::from(spread).powi(2);
        n += 1;
        println!(
            "frame {t:3}: tcp [{:.3}, {:.3}, {:.3}] demo +{} [{:.3}, {:.3}, {:.3}] mean [{:.3}, {:.3}, {:.3}] error {:.1} cm spread {:.1} cm, gripper {} / demo {}",
            s.state[0],
            s.state[1],
            s.state[2],
            k + 1,
            target[0],
            target[1],
            target[2],
            mean[0],
            mean[1],
            mean[2],
            100.0 * error,
            100.0 * spread,
            decision.chunks[0][k][7],
            target[7]
        );
    }
    println!(
        "RMS over {n} frames: error of the mean {:.2} cm, spread {:.2} cm",
        100.0 * (error_sq / n.max(1) as f64).sqrt(),
        100.0 * (spread_sq / n.max(1) as f64).sqrt()
    );
}
