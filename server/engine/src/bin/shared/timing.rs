//! Timing helpers shared by engine-bench and scaling-bench.

use std::time::Instant;

/// Seconds per call: the fastest of the repetitions after one warm-up (at least 3, up to
/// `min_time`): the machine is shared, and the minimum is the least disturbed.
pub fn time_it(min_time: f64, mut f: impl FnMut()) -> f64 {
    f();
    let mut best = f64::INFINITY;
    let (start, mut n) = (Instant::now(), 0);
    while n < 3 || (start.elapsed().as_secs_f64() < min_time && n < 200) {
        let t = Instant::now();
        f();
        best = best.min(t.elapsed().as_secs_f64());
        n += 1;
    }
    best
}

/// The 1, 5 and 15 minute load averages, as `/proc/loadavg` writes them.
pub fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg").map_or("?".into(), |s| {
        s.split_whitespace().take(3).collect::<Vec<_>>().join(" ")
    })
}
