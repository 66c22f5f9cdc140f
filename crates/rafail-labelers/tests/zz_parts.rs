//! TEMPORARY micro benchmark.
use std::time::Instant;

use burn::module::Module;
use burn::nn::{BiLstmConfig, LinearConfig};
use burn::tensor::{Device, Distribution, Tensor};
use rafail_labelers::CnnConfig;

fn cpu() -> f64 {
    let s = std::fs::read_to_string("/proc/thread-self/stat").unwrap();
    let f: Vec<&str> = s.rsplit(')').next().unwrap().split_whitespace().collect();
    (f[11].parse::<f64>().unwrap() + f[12].parse::<f64>().unwrap()) / 100.0
}

fn time(name: &str, reps: usize, mut f: impl FnMut()) {
    f();
    let (t, c) = (Instant::now(), cpu());
    for _ in 0..reps {
        f();
    }
    eprintln!(
        "{name}: wall {:.1} ms, cpu {:.1} ms",
        t.elapsed().as_secs_f64() * 1e3 / reps as f64,
        (cpu() - c) * 1e3 / reps as f64
    );
}

#[test]
#[ignore]
fn parts() {
    let ad = Device::flex().autodiff();
    for (name, cfg, cin, b) in [
        ("imp default 48/16 s2 x32", CnnConfig::default(), 12, 32),
        (
            "imp 32/16 s1 pool x32",
            CnnConfig {
                input_size: 32,
                width: 16,
                blocks: vec![1, 1, 1, 1],
                stem_stride: 1,
                stem_pool: true,
            },
            12,
            32,
        ),
        (
            "imp 48/8 s2 x32",
            CnnConfig {
                input_size: 48,
                width: 8,
                blocks: vec![1, 1, 1, 1],
                stem_stride: 2,
                stem_pool: false,
            },
            12,
            32,
        ),
        (
            "prog 32/8 s1 pool x400",
            CnnConfig {
                input_size: 32,
                width: 8,
                blocks: vec![1, 1, 1, 1],
                stem_stride: 1,
                stem_pool: true,
            },
            3,
            400,
        ),
        (
            "prog 32/8 s2 x400",
            CnnConfig {
                input_size: 32,
                width: 8,
                blocks: vec![1, 1, 1, 1],
                stem_stride: 2,
                stem_pool: false,
            },
            3,
            400,
        ),
        (
            "prog 48/8 s2 pool x400",
            CnnConfig {
                input_size: 48,
                width: 8,
                blocks: vec![1, 1, 1],
                stem_stride: 2,
                stem_pool: true,
            },
            3,
            400,
        ),
    ] {
        let net = cfg.init(cin, &ad);
        let s = cfg.input_size;
        let x = Tensor::<4>::random([b, cin, s, s], Distribution::Normal(0.0, 1.0), &ad);
        time(&format!("{name} fwd"), 3, || {
            let _ = net.valid().forward(x.clone().inner()).into_data();
        });
        time(&format!("{name} fwd+bwd"), 3, || {
            let y = net.forward(x.clone());
            let _ = y.sum().backward();
        });
    }
    let lstm = BiLstmConfig::new(64, 32, true).init(&ad);
    let head = LinearConfig::new(32, 1).init(&ad);
    let x = Tensor::<3>::random([4, 100, 64], Distribution::Normal(0.0, 1.0), &ad);
    time("lstm 4x100x64 fwd+bwd (one direction)", 3, || {
        let (o, _) = lstm.forward.forward(x.clone(), None);
        let _ = head.forward(o).sum().backward();
    });
    let x1 = Tensor::<3>::random([1, 100, 64], Distribution::Normal(0.0, 1.0), &ad);
    time("lstm 1x100x64 fwd+bwd (one direction)", 3, || {
        let (o, _) = lstm.forward.forward(x1.clone(), None);
        let _ = head.forward(o).sum().backward();
    });
}
