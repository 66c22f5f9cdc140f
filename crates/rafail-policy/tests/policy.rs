//! A tiny policy trained on two simulated pickplace demonstrations: the flow loss falls, the
//! chunks it samples follow the demonstrations better than untrained ones, decisions are
//! reproducible for a seed, the heads stay in (0, 1), and the file round-trips and refuses
//! damage.

use std::path::PathBuf;

use burn::tensor::Device;
use rafail_data::EpisodeStore;
use rafail_policy::{Demonstrations, Frame, PolicyConfig, chunk_rmse, file, train};

fn demo_store(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("rafail-policy-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    rafail_sim::generate::generate(
        rafail::task("pickplace").unwrap(),
        &rafail_sim::scenario::Scenario::default(),
        rafail_sim::generate::Counts {
            demos: 2,
            rollouts: 0,
            fresh_demos: 0,
        },
        11,
        &dir,
        &|| {},
    )
    .unwrap();
    dir.join("demos.zarr")
}

fn tiny() -> PolicyConfig {
    PolicyConfig {
        points: 64,
        horizon: 4,
        execute: 2,
        integration_steps: 4,
        crop_below_z: Some(0.005),
        point_widths: vec![16, 32],
        state_widths: vec![16],
        embedding: 32,
        velocity_widths: vec![64, 64],
        steps: 1000,
        batch: 16,
        learning_rate: 3e-3,
        head_weight: 1.0,
        seed: 3,
        // The displaced frames train chunks off the demonstrations on purpose; this test
        // measures how well the demonstrations themselves are fitted.
        recovery_shift: 0.0,
        ..PolicyConfig::default()
    }
}

#[test]
fn a_tiny_policy_learns_the_demonstrations_and_round_trips() {
    let path = demo_store("learns");
    let store = EpisodeStore::open(&path).unwrap();
    let config = tiny();
    let demos = Demonstrations::from_store(&store, &config).unwrap();
    assert_eq!(demos.episodes, 2);
    assert_eq!(demos.relationships, 3);
    let device = Device::flex();
    let untrained = train(
        "pickplace",
        &demos,
        &PolicyConfig { steps: 0, ..tiny() },
        &device,
        &mut |_| {},
    )
    .unwrap()
    .0;
    let mut seen = 0;
    let (policy, report) = train("pickplace", &demos, &config, &device, &mut |s| {
        seen = s.step;
    })
    .unwrap();
    assert_eq!(seen, config.steps);
    assert!(
        report.flow_loss.1 < 0.5 * report.flow_loss.0,
        "flow loss {:?}",
        report.flow_loss
    );
    assert!(
        report.head_loss.1 < report.head_loss.0,
        "head loss {:?}",
        report.head_loss
    );
    // Open loop, its chunks follow the demonstrated ones at less than half the untrained error.
    let (before, after) = (
        chunk_rmse(&untrained, &demos, 10),
        chunk_rmse(&policy, &demos, 10),
    );
    eprintln!("chunk RMSE {before} m -> {after} m");
    assert!(after < 0.5 * before, "chunk RMSE {before} m -> {after} m");

    // Reproducible for a seed; another seed samples another chunk.
    let s = &demos.samples[5];
    let frame = Frame {
        cloud: &s.points,
        entities: &s.entities,
        state: &s.state,
    };
    let a = policy.decide(frame, 3, 42);
    assert_eq!(a, policy.decide(frame, 3, 42));
    assert_ne!(a.chunks, policy.decide(frame, 3, 43).chunks);
    // The heads alone say what the decision said, for the same seed.
    let observed = policy.observe(frame, 42);
    assert_eq!(
        (&observed.importance, observed.progress, &observed.embedding),
        (&a.importance, a.progress, &a.embedding)
    );
    assert_eq!((a.chunks.len(), a.chunks[0].len()), (3, config.horizon));
    assert_ne!(a.chunks[0], a.chunks[1], "independent noise per sample");
    assert!(
        a.importance
            .iter()
            .chain([&a.progress])
            .all(|v| *v > 0.0 && *v < 1.0)
    );
    assert_eq!(
        (a.importance.len(), a.embedding.len()),
        (3, config.embedding)
    );

    // The file: identical decisions after a round trip; damage is refused with the reason.
    let bytes = file::to_bytes(&policy);
    let loaded = file::from_bytes(&bytes, "p.rfp", &device).unwrap();
    assert_eq!(loaded.decide(frame, 3, 42), a);
    let mut flipped = bytes.clone();
    let middle = flipped.len() / 2;
    flipped[middle] ^= 0x10;
    for (damaged, expected) in [
        (flipped, "checksum mismatch"),
        (bytes[..bytes.len() - 9].to_vec(), "checksum mismatch"),
        (b"RFBUNDLE and more".to_vec(), "not a policy file"),
        (
            [b"RFPOLICY".as_slice(), &[9, 0, 0, 0, 0]].concat(),
            "format version 9",
        ),
    ] {
        let err = file::from_bytes(&damaged, "p.rfp", &device).unwrap_err();
        assert!(err.contains(expected), "{err}");
        assert!(err.starts_with("p.rfp: "), "{err}");
    }
    let _ = std::fs::remove_dir_all(path.parent().unwrap());
}
