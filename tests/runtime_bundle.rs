//! Model bundles: a written bundle loads and round-trips, and every refusal case of issue 4 is
//! refused with its own error (and a message that names the problem), leaving the detector
//! without a model.

#![cfg(rafail_task_pickplace)]

use rafail::pickplace as t;
use rafail::runtime::bundle::{self, Bundle, BundleError, Section, Shape};
use rafail::runtime::report::TickStatus;
use rafail::runtime::{Slot, synthetic};

fn fresh() -> Box<t::Detector> {
    t::Detector::boxed(&t::TASK).unwrap()
}

/// Loads `bytes` into a detector that had a good model; returns the error and checks that the
/// detector then reports no model.
fn refused(bytes: &[u8]) -> BundleError {
    let mut det = fresh();
    det.load_bundle(&Bundle::random(&t::TASK, 1)).unwrap();
    let err = det.load(bytes).expect_err("must be refused");
    assert!(!det.is_loaded());
    let obs = t::Observation::new(1, 0);
    assert_eq!(
        det.evaluate(Some(&obs), Slot::default()).status,
        TickStatus::NoModel
    );
    assert!(!err.to_string().is_empty());
    err
}

fn with(f: impl FnOnce(&mut Bundle)) -> Vec<u8> {
    let mut bundle = Bundle::random(&t::TASK, 1);
    f(&mut bundle);
    bundle.to_bytes()
}

#[test]
fn a_written_bundle_round_trips_and_loads() {
    let bundle = Bundle::random(&t::TASK, 9);
    let bytes = bundle.to_bytes();
    assert_eq!(&bytes[..8], b"RAFAILMB");
    assert_eq!(Bundle::from_bytes(&bytes).unwrap(), bundle);
    assert_eq!(Bundle::random(&t::TASK, 9), bundle, "seeded");
    assert_ne!(Bundle::random(&t::TASK, 10), bundle);
    let (enc, rnd, aux) = bundle.expected_params().unwrap();
    assert_eq!(
        (enc, rnd, aux),
        (t::ENCODER_PARAMS, t::RND_PARAMS, t::AUX_PARAMS)
    );
    assert_eq!(bundle.encoder.len(), t::ENCODER_PARAMS);
    let mut det = fresh();
    det.load(&bytes).unwrap();
    assert!(det.is_loaded());

    // Via a file, as training will hand it over.
    let path = std::env::temp_dir().join(format!("rafail-bundle-{}.bin", std::process::id()));
    bundle.write_file(&path).unwrap();
    let read = std::fs::read(&path).unwrap();
    std::fs::remove_file(&path).unwrap();
    det.load(&read).unwrap();
    let mut obs = Box::new(t::Observation::default());
    synthetic::fill(
        &mut obs,
        &t::TASK,
        &synthetic::SceneSpec::full(&t::TASK),
        1,
        1,
        0,
    );
    assert_eq!(
        det.evaluate(Some(&obs), Slot::default()).status,
        TickStatus::Evaluated
    );
}

#[test]
fn another_task_or_spec_is_refused() {
    let err = refused(&with(|b| b.task = "uprighting".into()));
    assert!(
        matches!(err, BundleError::WrongTask { expected: "pickplace", found } if found.as_str() == "uprighting")
    );
    assert!(err.to_string().contains("`uprighting`"));
    let err = refused(&with(|b| b.spec_hash ^= 1));
    assert_eq!(
        err,
        BundleError::SpecHash {
            expected: t::SPEC_HASH,
            found: t::SPEC_HASH ^ 1
        }
    );
}

#[test]
fn a_wrong_version_bad_magic_damage_or_truncation_is_refused() {
    let good = Bundle::random(&t::TASK, 1).to_bytes();
    let mut bytes = good.clone();
    bytes[8] = bundle::FORMAT_VERSION as u8 + 1;
    assert_eq!(
        refused(&bytes),
        BundleError::UnsupportedVersion {
            found: bundle::FORMAT_VERSION + 1,
            supported: bundle::FORMAT_VERSION
        }
    );
    let mut bytes = good.clone();
    bytes[0] = b'X';
    assert_eq!(refused(&bytes), BundleError::BadMagic);
    let mut bytes = good.clone();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    assert!(matches!(refused(&bytes), BundleError::Checksum { .. }));
    assert!(matches!(
        refused(&good[..good.len() - 10]),
        BundleError::Truncated { .. }
    ));
    assert!(matches!(
        refused(&good[..12]),
        BundleError::Truncated {
            needed: 20,
            found: 12
        }
    ));
    let mut bytes = good.clone();
    bytes.push(0);
    assert_eq!(refused(&bytes), BundleError::TrailingBytes { count: 1 });
    assert_eq!(
        Bundle::from_bytes(&bytes).unwrap_err(),
        BundleError::TrailingBytes { count: 1 }
    );
}

#[test]
fn shapes_that_do_not_fit_the_compiled_capacities_are_refused() {
    let err = refused(&with(|b| b.shapes.encoder_widths[2] = 96));
    assert_eq!(
        err,
        BundleError::Shape {
            shape: Shape::EncoderWidth(2),
            expected: 128,
            found: 96
        }
    );
    assert!(err.to_string().contains("encoder_widths[2] is 96"));
    assert!(matches!(
        refused(&with(|b| b.shapes.encoder_widths.push(64))),
        BundleError::Shape {
            shape: Shape::EncoderLayers,
            expected: 3,
            found: 4
        }
    ));
    assert!(matches!(
        refused(&with(|b| b.shapes.knn_k = 8)),
        BundleError::Shape {
            shape: Shape::KnnK,
            expected: 16,
            found: 8
        }
    ));
    assert!(matches!(
        refused(&with(|b| b.shapes.points_per_pair = 512)),
        BundleError::Shape {
            shape: Shape::PointsPerPair,
            ..
        }
    ));
    assert!(matches!(
        refused(&with(|b| b.shapes.rnd_widths[0] = 64)),
        BundleError::Shape {
            shape: Shape::RndWidth(0),
            ..
        }
    ));
    assert!(matches!(
        refused(&with(|b| b.thresholds.push(1.0))),
        BundleError::Shape {
            shape: Shape::Thresholds,
            expected: 3,
            found: 4
        }
    ));
    assert!(matches!(
        refused(&with(|b| {
            b.encoder.pop();
        })),
        BundleError::Shape {
            shape: Shape::EncoderParams,
            ..
        }
    ));
    assert!(matches!(
        refused(&with(|b| {
            b.rnd[1].params.pop();
        })),
        BundleError::Shape {
            shape: Shape::RndParams(1),
            ..
        }
    ));
    assert!(matches!(
        refused(&with(|b| b.estimator.push(0.0))),
        BundleError::Shape {
            shape: Shape::AuxParams,
            ..
        }
    ));
}

#[test]
fn unusable_values_and_other_detection_settings_are_refused() {
    assert_eq!(
        refused(&with(|b| b.encoder[12345] = f32::NAN)),
        BundleError::BadValue {
            section: Section::Encoder,
            index: 12345
        }
    );
    // A zero latent standard deviation of relationship 2 (the block starts with mean, std).
    assert_eq!(
        refused(&with(|b| b.rnd[2].params[t::LATENT_DIM + 5] = 0.0)),
        BundleError::BadValue {
            section: Section::Rnd(2),
            index: t::LATENT_DIM as u32 + 5
        }
    );
    assert_eq!(
        refused(&with(|b| b.thresholds[1] = -1.0)),
        BundleError::BadValue {
            section: Section::Thresholds,
            index: 1
        }
    );
    assert!(matches!(
        refused(&with(|b| b.estimator[3] = f32::INFINITY)),
        BundleError::BadValue {
            section: Section::Estimator,
            index: 3
        }
    ));
    assert_eq!(
        // 2 = `none`, which no shipped spec uses.
        refused(&with(|b| b.gate_mode = 2)),
        BundleError::DetectionMismatch
    );
    assert_eq!(
        refused(&with(|b| b.theta_imp = 0.6)),
        BundleError::DetectionMismatch
    );
    assert!(matches!(
        refused(&with(|b| b.theta_imp = 1.5)),
        BundleError::BadValue {
            section: Section::ThetaImp,
            ..
        }
    ));
}

/// A valid bundle with every weight array cut to a few values: its payload is small enough to
/// mutate 100,000 times in a debug test, and it exercises every field of the decoder.
fn small_bundle_bytes(seed: u64) -> Vec<u8> {
    let mut bundle = Bundle::random(&t::TASK, seed);
    bundle.encoder.truncate(7);
    bundle.estimator.truncate(5);
    for rnd in &mut bundle.rnd {
        rnd.params.truncate(3);
    }
    bundle.to_bytes()
}

#[test]
fn the_loader_survives_100k_mutated_bundles() {
    use rafail::runtime::prng::SplitMix64;
    let mut rng = SplitMix64::new(0xb0_0d1e);
    let valid = small_bundle_bytes(3);
    let payload_at = bundle::HEADER_LEN;
    let mut decoded = 0_u32;
    for case in 0..100_000_u64 {
        let mut m = valid.clone();
        let body_len = m.len() - payload_at;
        let at = payload_at + (rng.next_u64() % body_len as u64) as usize;
        match case % 5 {
            0 => m[at] ^= 1 << (rng.next_u64() % 8),
            1 => m[at] = rng.next_u64() as u8,
            // A huge length or count written over a varint.
            2 => {
                let end = (at + 5).min(m.len());
                m.splice(at..end, [0xff, 0xff, 0xff, 0xff, 0x0f]);
            }
            3 => m.truncate(at),
            _ => m.extend((0..1 + rng.next_u64() % 8).map(|_| rng.next_u64() as u8)),
        }
        // Re-sealed, so the decoder behind the checksum sees the damage; unsealed, so the
        // checksum does.
        let unsealed = m.clone();
        let body = m.split_off(payload_at);
        let mut sealed = bundle::header(&body).to_vec();
        sealed.extend_from_slice(&body);
        for bytes in [&sealed, &unsealed] {
            let outcome = std::panic::catch_unwind(|| Bundle::from_bytes(bytes).is_ok());
            match outcome {
                Ok(ok) => decoded += u32::from(ok),
                Err(_) => panic!("case {case}: the loader panicked on {bytes:02x?}"),
            }
        }
    }
    // Some mutations leave a decodable bundle (a flipped weight bit): the test reaches the
    // decoder's accepting path too.
    assert!(decoded > 0);
    // A payload cut inside a field says where that field starts (the task string's length
    // byte, its text and the 8-byte hash varint come first: the shapes start after them).
    let body = &valid[payload_at..payload_at + 24];
    let mut sealed = bundle::header(body).to_vec();
    sealed.extend_from_slice(body);
    match Bundle::from_bytes(&sealed) {
        Err(e @ BundleError::Malformed { field, offset }) => {
            assert!(offset > 0 && offset <= 24, "offset {offset}");
            assert_eq!(field, "shapes");
            let text = e.to_string();
            assert!(
                text.starts_with("model bundle field `shapes` does not decode at payload byte"),
                "{text}"
            );
            assert!(
                text.contains(&format!("(file byte {})", offset + 20)),
                "{text}"
            );
        }
        other => panic!("a cut payload: {other:?}"),
    }
    // The full-size bundle through the detector's checks: mutated shapes, lengths and values
    // are refused with a typed error, never a panic.
    let full = Bundle::random(&t::TASK, 5).to_bytes();
    let mut det = fresh();
    for case in 0..200_u64 {
        let mut m = full.clone();
        let at = payload_at + (rng.next_u64() % 256) as usize;
        m[at] ^= 1 << (case % 8);
        let body = m.split_off(payload_at);
        let mut sealed = bundle::header(&body).to_vec();
        sealed.extend_from_slice(&body);
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let _ = det.load(&sealed);
        }));
        assert!(outcome.is_ok(), "case {case}: load panicked");
    }
}
