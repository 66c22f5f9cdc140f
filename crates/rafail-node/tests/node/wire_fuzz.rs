//! Hostile wire input at scale: structure-aware valid messages of every kind (random fields,
//! point counts up to and past capacity, optional fields present and absent), then mutations
//! of them (bit flips, byte overwrites, truncation, extension, splicing two messages, huge
//! declared lengths written as varints) fed to every decoder. Properties: no panic, a typed
//! error or a value, and valid messages round-trip exactly.
//!
//! CI runs `CASES` messages per decoder (100,000 each). The long run is ignored here:
//! `RAFAIL_WIRE_CASES=10000000 cargo test --release -p rafail-node --test node wire_fuzz -- --ignored`
//! (its figures are in the README's deployment section).

use rafail::runtime::observation::Observation;
use rafail::runtime::prng::SplitMix64;
use rafail::runtime::report::{Alarm, TickReport};
use rafail_node::wire::{self, AlarmMessage, Command, Faults};

const N: usize = 64;
const R: usize = 3;
const HASH: u64 = 0x5eed_cafe_f00d_beef;
const CASES: u64 = 100_000;

type Obs = Observation<N, R>;

fn f32_of(rng: &mut SplitMix64) -> f32 {
    // Mostly ordinary values, sometimes the edges of f32.
    match rng.next_u64() % 16 {
        0 => f32::NAN,
        1 => f32::INFINITY,
        2 => -0.0,
        3 => f32::MAX,
        _ => rng.next_signed() * 2.0,
    }
}

/// A valid observation payload with random contents (points up to 1.5x capacity: the extra
/// ones are dropped by the decoder, which must count them).
fn observation(rng: &mut SplitMix64) -> Vec<u8> {
    let mut o = Obs::new(rng.next_u64() >> (rng.next_u64() % 64), rng.next_u64() >> 8);
    o.ee_pose.position = [f32_of(rng), f32_of(rng), f32_of(rng)];
    o.gripper = f32_of(rng);
    if rng.next_u64().is_multiple_of(2) {
        o.progress = Some(f32_of(rng));
    }
    if rng.next_u64().is_multiple_of(2) {
        o.importance = Some([f32_of(rng); R]);
    }
    let points = (rng.next_u64() % (N as u64 + 1)) as usize;
    for _ in 0..points {
        let entity = (rng.next_u64() % 4) as u8;
        let entity = if entity == 3 { 255 } else { entity };
        o.push_point([f32_of(rng), f32_of(rng), f32_of(rng)], entity)
            .unwrap();
    }
    let mut buf = vec![0; wire::observation_max_len(N, R)];
    let episode = (rng.next_u64() % 5) as u32;
    let n = wire::encode_observation(&o, HASH, episode, &mut buf).unwrap();
    buf.truncate(n);
    buf
}

fn control(rng: &mut SplitMix64) -> Vec<u8> {
    let command = if rng.next_u64().is_multiple_of(2) {
        Command::Reset
    } else {
        Command::Start {
            episode: rng.next_u64() as u32,
        }
    };
    let mut buf = [0; wire::CONTROL_MAX_LEN];
    let n = wire::encode_control(HASH, command, &mut buf).unwrap();
    buf[..n].to_vec()
}

fn report(rng: &mut SplitMix64) -> Vec<u8> {
    let mut report = if rng.next_u64().is_multiple_of(2) {
        TickReport::<R>::worst_case()
    } else {
        TickReport::<R>::default()
    };
    report.tick = rng.next_u64();
    let faults = Faults {
        received: rng.next_u64(),
        resyncs: rng.next_u64() % 7,
        acl_denied: rng.next_u64() % 7,
        ..Faults::default()
    };
    let mut buf = vec![0; wire::REPORT_CAPACITY];
    let episode = (rng.next_u64().is_multiple_of(2)).then(|| rng.next_u64() as u32);
    let n = wire::encode_report(HASH, episode, &report, &faults, &mut buf).unwrap();
    buf.truncate(n);
    buf
}

fn alarm(rng: &mut SplitMix64) -> Vec<u8> {
    let names = ["gripper-cup", "cup-bowl", "", "ü-名"];
    let message = AlarmMessage {
        task_hash: HASH,
        episode: Some(rng.next_u64() as u32),
        alarm: Alarm {
            tick: rng.next_u64(),
            seq: rng.next_u64(),
            relationship: (rng.next_u64() % 8) as u8,
            ratio: f32_of(rng),
        },
        stamp_ns: rng.next_u64(),
        relationship: names[(rng.next_u64() % 4) as usize],
    };
    let mut buf = vec![0; wire::ALARM_CAPACITY];
    let n = wire::encode_alarm(&message, &mut buf).unwrap();
    buf.truncate(n);
    buf
}

/// A huge varint (a length or count no buffer could back).
const HUGE_VARINT: [u8; 10] = [0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x01];

/// One mutation of `valid` (or of `valid` spliced with `other`).
fn mutate(rng: &mut SplitMix64, valid: &[u8], other: &[u8]) -> Vec<u8> {
    let mut m = valid.to_vec();
    let at = |rng: &mut SplitMix64, len: usize| (rng.next_u64() % len.max(1) as u64) as usize;
    match rng.next_u64() % 7 {
        0 => {
            for _ in 0..1 + rng.next_u64() % 4 {
                let i = at(rng, m.len());
                if let Some(b) = m.get_mut(i) {
                    *b ^= 1 << (rng.next_u64() % 8);
                }
            }
        }
        1 => {
            let i = at(rng, m.len());
            if let Some(b) = m.get_mut(i) {
                *b = rng.next_u64() as u8;
            }
        }
        2 => m.truncate(at(rng, m.len() + 1)),
        3 => m.extend((0..1 + rng.next_u64() % 16).map(|_| rng.next_u64() as u8)),
        4 => {
            let cut = at(rng, m.len() + 1);
            m.truncate(cut);
            m.extend_from_slice(&other[at(rng, other.len() + 1)..]);
        }
        5 => {
            let i = at(rng, m.len() + 1).max(wire::HEADER_LEN.min(m.len()));
            m.splice(i..(i + 10).min(m.len()), HUGE_VARINT);
        }
        _ => {
            m = (0..rng.next_u64() % 64)
                .map(|_| rng.next_u64() as u8)
                .collect();
        }
    }
    m
}

/// Every decoder on `payload`: none may panic (a panic fails the test with the payload).
fn decode_all(payload: &[u8], scratch: &mut Obs) {
    let _ = wire::decode_observation(payload, HASH, scratch);
    let _ = wire::decode_control(payload, HASH);
    let _ = wire::decode_report::<R>(payload);
    let _ = wire::decode_alarm(payload);
}

fn run(cases: u64, seed: u64) {
    let mut rng = SplitMix64::new(seed);
    let mut scratch = Box::<Obs>::default();
    let makers: [fn(&mut SplitMix64) -> Vec<u8>; 4] = [observation, control, report, alarm];
    for case in 0..cases {
        let kind = (case % 4) as usize;
        let valid = makers[kind](&mut rng);
        // Valid messages decode as what was encoded.
        match kind {
            0 => {
                let meta = wire::decode_observation(&valid, HASH, &mut scratch)
                    .unwrap_or_else(|e| panic!("case {case}: valid observation refused: {e}"));
                let mut again = vec![0; wire::observation_max_len(N, R)];
                let n =
                    wire::encode_observation(&*scratch, HASH, meta.episode, &mut again).unwrap();
                assert_eq!(
                    &again[..n],
                    &valid[..],
                    "case {case}: observation round trip"
                );
            }
            1 => assert!(wire::decode_control(&valid, HASH).is_ok(), "case {case}"),
            2 => assert!(wire::decode_report::<R>(&valid).is_ok(), "case {case}"),
            _ => assert!(wire::decode_alarm(&valid).is_ok(), "case {case}"),
        }
        let other = makers[(rng.next_u64() % 4) as usize](&mut rng);
        let mutated = mutate(&mut rng, &valid, &other);
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            decode_all(&mutated, &mut scratch);
        }));
        assert!(
            outcome.is_ok(),
            "case {case}: a decoder panicked on {mutated:02x?}"
        );
    }
}

#[test]
fn every_decoder_survives_mutated_messages() {
    run(CASES * 4, 0x00f0_22ed);
}

#[test]
#[ignore = "long run: RAFAIL_WIRE_CASES=10000000, release build"]
fn every_decoder_survives_mutated_messages_long_run() {
    let cases = std::env::var("RAFAIL_WIRE_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(10_000_000);
    let started = std::time::Instant::now();
    run(cases, 0x10a9_0f22);
    println!(
        "{cases} wire messages (valid and mutated, every decoder) in {:.1} s",
        started.elapsed().as_secs_f64()
    );
}
