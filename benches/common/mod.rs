//! What the benches share: timing a fixed number of runs for the median / p99 / worst figures
//! printed beside criterion's estimates.

use std::time::{Duration, Instant};

/// Median, p99 and worst of `runs` timed calls of `f`.
pub fn timed(runs: usize, mut f: impl FnMut()) -> (Duration, Duration, Duration) {
    let mut times: Vec<Duration> = (0..runs)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed()
        })
        .collect();
    times.sort();
    let p99 = times[((runs * 99).div_ceil(100)).min(runs) - 1];
    (times[runs / 2], p99, times[runs - 1])
}

/// Milliseconds.
pub fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}
