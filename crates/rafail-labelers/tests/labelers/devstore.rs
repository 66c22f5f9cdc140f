//! Manual benchmark on an existing store (ignored by default): trains both labelers with
//! oracle preferences on all but the last three demonstrations and reports times and label
//! quality on those three.
//!
//! ```sh
//! RAFAIL_LABELERS_STORE=path/to/demos.zarr \
//!   cargo test --release -p rafail-labelers --test labelers devstore -- --ignored --nocapture
//! ```
//!
//! `RAFAIL_LABELERS_CONFIG` may name a TOML file with `[importance]` / `[progress]` tables
//! overriding the defaults; `RAFAIL_LABELERS_ONLY` = `importance` or `progress` trains one.

use std::time::Instant;

use rafail_labelers::{
    ImportanceConfig, ProgressConfig, device, spearman, train_importance, train_progress,
};
use serde::Deserialize;

#[derive(Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
struct Overrides {
    importance: ImportanceConfig,
    progress: ProgressConfig,
}

/// CPU seconds of this thread (training is single-threaded on the flex backend, so this is
/// the wall time an idle machine would show).
fn cpu_seconds() -> f32 {
    let Ok(s) = std::fs::read_to_string("/proc/thread-self/stat") else {
        return 0.0;
    };
    let f: Vec<&str> = s
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f32>().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / 100.0
}

/// Fraction of strict labels whose sign the predicted difference gets right.
fn accuracy(pairs: impl Iterator<Item = (i8, f32)>) -> f32 {
    let (mut right, mut n) = (0usize, 0usize);
    for (y, d) in pairs.filter(|p| p.0 != 0) {
        n += 1;
        right += usize::from(f32::from(y) * d > 0.0);
    }
    right as f32 / n.max(1) as f32
}

#[test]
#[ignore = "manual benchmark; needs RAFAIL_LABELERS_STORE"]
fn train_on_store() {
    let Ok(path) = std::env::var("RAFAIL_LABELERS_STORE") else {
        eprintln!("RAFAIL_LABELERS_STORE not set; nothing to do");
        return;
    };
    let overrides: Overrides = match std::env::var("RAFAIL_LABELERS_CONFIG") {
        Ok(file) => toml::from_str(&std::fs::read_to_string(file).unwrap()).unwrap(),
        Err(_) => Overrides::default(),
    };
    let only = std::env::var("RAFAIL_LABELERS_ONLY").unwrap_or_default();
    let mut data = crate::common::read_store(std::path::Path::new(&path));
    if let Ok(fraction) = std::env::var("RAFAIL_LABELERS_PAUSE") {
        crate::common::with_pauses(&mut data, fraction.parse().unwrap(), 4);
    }
    let n = data.images.len();
    assert!(n >= 4, "need at least 4 demonstrations");
    let train: Vec<usize> = (0..n - 3).collect();
    let held_out: Vec<usize> = (n - 3..n).collect();
    let prefs = crate::common::oracle(&data, &train, 600, 1);
    let test_prefs = crate::common::oracle(&data, &held_out, 600, 2);
    let frames: usize = data.images.iter().map(|e| e.frames).sum();
    eprintln!("{n} episodes, {frames} frames, {} prefs", prefs.len());
    let dev = device("cpu").unwrap();

    if only != "progress" {
        let (t, c) = (Instant::now(), cpu_seconds());
        let (imp, curve) = train_importance(
            &dev,
            &data.images,
            &prefs,
            data.relationships,
            &overrides.importance,
            1,
            &mut |_| {},
        )
        .unwrap();
        let train_s = t.elapsed().as_secs_f32();
        let train_cpu = cpu_seconds() - c;
        let t = Instant::now();
        let labels: Vec<Vec<Vec<f32>>> = held_out
            .iter()
            .map(|&e| imp.label_frames(&data.images[e]))
            .collect();
        let label_s = t.elapsed().as_secs_f32();
        let (first, last) = crate::common::first_last(&curve.total, 20);
        eprintln!(
            "importance: train {train_s:.1} s (cpu {train_cpu:.1} s), label {} frames {label_s:.1} s, loss {first:.4} -> {last:.4}",
            held_out
                .iter()
                .map(|&e| data.images[e].frames)
                .sum::<usize>()
        );
        let window_scores: Vec<Vec<Vec<f32>>> = (0..n)
            .map(|e| {
                if held_out.contains(&e) {
                    let starts: Vec<usize> = (0..data.images[e].frames).collect();
                    imp.score_windows(&data.images[e], &starts)
                } else {
                    Vec::new()
                }
            })
            .collect();
        let score = |e: usize, start: u32| window_scores[e][start as usize].clone();
        let acc = accuracy(test_prefs.iter().flat_map(|p| {
            let r0 = score(p.window0.episode as usize, p.window0.start);
            let r1 = score(p.window1.episode as usize, p.window1.start);
            p.importance
                .iter()
                .zip(r0.iter().zip(r1))
                .map(|(&y, (a, b))| (y, b - a))
                .collect::<Vec<_>>()
        }));
        eprintln!("  held-out strict pair accuracy {acc:.3}");
        for k in 0..data.relationships {
            let (mut p, mut g): (Vec<f32>, Vec<f32>) = (Vec::new(), Vec::new());
            for (i, &e) in held_out.iter().enumerate() {
                p.extend(labels[i].iter().map(|r| r[k]));
                g.extend(
                    data.importance[e]
                        .chunks_exact(data.relationships)
                        .map(|r| r[k]),
                );
            }
            let mae = p.iter().zip(&g).map(|(a, b)| (a - b).abs()).sum::<f32>() / p.len() as f32;
            eprintln!(
                "  relationship {k}: Spearman {:.3}, MAE {mae:.3}",
                spearman(&p, &g)
            );
        }
    }

    if only != "importance" {
        let (t, c) = (Instant::now(), cpu_seconds());
        let (prog, curve) = train_progress(
            &dev,
            &data.images,
            &prefs,
            &overrides.progress,
            1,
            &mut |_| {},
        )
        .unwrap();
        let train_s = t.elapsed().as_secs_f32();
        let train_cpu = cpu_seconds() - c;
        let (first, last) = crate::common::first_last(&curve.total, 20);
        let (mut p, mut g): (Vec<f32>, Vec<f32>) = (Vec::new(), Vec::new());
        let t = Instant::now();
        for &e in &held_out {
            p.extend(prog.label_frames(&data.images[e]));
            g.extend(&data.progress[e]);
        }
        let label_s = t.elapsed().as_secs_f32();
        let mae = p.iter().zip(&g).map(|(a, b)| (a - b).abs()).sum::<f32>() / p.len() as f32;
        eprintln!(
            "progress: train {train_s:.1} s (cpu {train_cpu:.1} s), label {label_s:.1} s, loss {first:.4} -> {last:.4}, \
             held-out pooled Spearman {:.4}, MAE {mae:.3}",
            spearman(&p, &g)
        );
        let labels: Vec<Vec<f32>> = (0..n)
            .map(|e| {
                if held_out.contains(&e) {
                    prog.label_frames(&data.images[e])
                } else {
                    Vec::new()
                }
            })
            .collect();
        let mean = |p: &[f32], s: u32| {
            (0..4)
                .map(|j| p[(s as usize + j).min(p.len() - 1)])
                .sum::<f32>()
                / 4.0
        };
        let acc = accuracy(test_prefs.iter().map(|c| {
            let p0 = mean(&labels[c.window0.episode as usize], c.window0.start);
            let p1 = mean(&labels[c.window1.episode as usize], c.window1.start);
            (c.progress, p1 - p0)
        }));
        eprintln!("  held-out strict pair accuracy {acc:.3}");
        // The baseline every monotone labeler gets: normalised time.
        let (mut tp, mut tg): (Vec<f32>, Vec<f32>) = (Vec::new(), Vec::new());
        for &e in &held_out {
            let t = data.images[e].frames;
            tp.extend((0..t).map(|i| i as f32 / (t - 1) as f32));
            tg.extend(&data.progress[e]);
        }
        let mae = tp.iter().zip(&tg).map(|(a, b)| (a - b).abs()).sum::<f32>() / tp.len() as f32;
        let time_acc = accuracy(test_prefs.iter().map(|c| {
            let t = |e: u32, s: u32| {
                let len = data.images[e as usize].frames as f32;
                (s as f32 + 1.5) / (len - 1.0)
            };
            (
                c.progress,
                t(c.window1.episode, c.window1.start) - t(c.window0.episode, c.window0.start),
            )
        }));
        eprintln!(
            "  normalised-time baseline: Spearman {:.4}, MAE {mae:.3}, pair accuracy {time_acc:.3}",
            spearman(&tp, &tg)
        );
    }
}
