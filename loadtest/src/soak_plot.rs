//! The soak's plot: stacked time-series panels sharing the time axis (minutes): p50, p99,
//! server RSS, queue depth, answers/s and the host's load average, one point per window; the
//! warm-up windows shaded, and the fitted drift line (dashed) over the windows it was fitted on.
use std::fmt::Write;

use crate::drift::Drift;
use crate::plot::{esc, fmt_num, nice_max};
use crate::soak_window::Window;

const W: f64 = 960.0;
const H: f64 = 170.0;
const PAD_L: f64 = 64.0;
const PAD_R: f64 = 16.0;
const PAD_T: f64 = 24.0;
const PAD_B: f64 = 26.0;

struct Line {
    name: String,
    colour: &'static str,
    pts: Vec<(f64, f64)>,
    dashed: bool,
}

struct Panel {
    title: String,
    ylabel: &'static str,
    ymin: f64,
    ymax: f64,
    lines: Vec<Line>,
}

fn tick_step(span: f64) -> f64 {
    let raw = span / 8.0;
    let e = 10f64.powf(raw.log10().floor());
    for m in [1.0, 2.0, 2.5, 5.0, 10.0] {
        if m * e >= raw {
            return m * e;
        }
    }
    10.0 * e
}

fn draw(out: &mut String, p: &Panel, y0: f64, xmax: f64, shade_to: f64, last: bool) {
    let (pw, ph) = (W - PAD_L - PAD_R, H - PAD_T - PAD_B);
    let (ox, oy) = (PAD_L, y0 + PAD_T);
    let sx = |x: f64| ox + (x / xmax).clamp(0.0, 1.0) * pw;
    let span = if p.ymax > p.ymin {
        p.ymax - p.ymin
    } else {
        1.0
    };
    let sy = |y: f64| oy + ph - ((y - p.ymin) / span).clamp(-0.02, 1.05) * ph;
    let (head, tail) = p.title.split_once(" - ").unwrap_or((&p.title, ""));
    let _ = write!(
        out,
        r##"<g font-family="sans-serif" font-size="11"><text x="{}" y="{}"><tspan font-size="12" font-weight="bold">{}</tspan><tspan fill="#333"> {}</tspan></text>"##,
        ox,
        y0 + 16.0,
        esc(head),
        esc(tail)
    );
    if shade_to > 0.0 {
        let _ = write!(
            out,
            r##"<rect x="{ox}" y="{oy}" width="{:.1}" height="{ph}" fill="#f0f0f0"/>"##,
            sx(shade_to) - ox
        );
    }
    let _ = write!(
        out,
        r##"<rect x="{ox}" y="{oy}" width="{pw}" height="{ph}" fill="none" stroke="#999"/>"##
    );
    for i in 0..=5 {
        let y = p.ymin + span * i as f64 / 5.0;
        let py = sy(y);
        let _ = write!(
            out,
            r##"<line x1="{ox}" y1="{py:.1}" x2="{}" y2="{py:.1}" stroke="#e4e4e4"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
            ox + pw,
            ox - 4.0,
            py + 4.0,
            fmt_num(y)
        );
    }
    let step = tick_step(xmax);
    let mut x = 0.0;
    while x <= xmax + 1e-9 {
        let px = sx(x);
        let _ = write!(
            out,
            r##"<line x1="{px:.1}" y1="{oy}" x2="{px:.1}" y2="{}" stroke="#f4f4f4"/><text x="{px:.1}" y="{}" text-anchor="middle">{}</text>"##,
            oy + ph,
            oy + ph + 13.0,
            fmt_num(x)
        );
        x += step;
    }
    if last {
        let _ = write!(
            out,
            r##"<text x="{}" y="{}" text-anchor="middle">minutes since the start</text>"##,
            ox + pw / 2.0,
            oy + ph + 25.0
        );
    }
    let _ = write!(
        out,
        r##"<text transform="translate({},{}) rotate(-90)" text-anchor="middle">{}</text>"##,
        14.0,
        oy + ph / 2.0,
        esc(p.ylabel)
    );
    // Legends right-aligned on the title row, right to left.
    let mut lx = ox + pw;
    for l in p.lines.iter().rev() {
        lx -= 30.0 + 6.6 * l.name.chars().count() as f64;
        let dash = if l.dashed {
            r##" stroke-dasharray="6,4""##
        } else {
            ""
        };
        let _ = write!(
            out,
            r##"<line x1="{lx:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="{}" stroke-width="2"{dash}/><text x="{:.1}" y="{:.1}">{}</text>"##,
            y0 + 12.0,
            lx + 16.0,
            y0 + 12.0,
            l.colour,
            lx + 20.0,
            y0 + 16.0,
            esc(&l.name)
        );
    }
    for l in &p.lines {
        // Gaps (NaN) split the line.
        let mut runs: Vec<Vec<String>> = vec![Vec::new()];
        for &(x, y) in &l.pts {
            if y.is_finite() {
                runs.last_mut()
                    .unwrap()
                    .push(format!("{:.1},{:.1}", sx(x), sy(y)));
            } else if !runs.last().unwrap().is_empty() {
                runs.push(Vec::new());
            }
        }
        let dash = if l.dashed {
            r##" stroke-dasharray="6,4""##
        } else {
            ""
        };
        for r in runs.iter().filter(|r| !r.is_empty()) {
            let _ = write!(
                out,
                r##"<polyline points="{}" fill="none" stroke="{}" stroke-width="{}"{dash}/>"##,
                r.join(" "),
                l.colour,
                if l.dashed { 1.5 } else { 1.2 }
            );
        }
    }
    out.push_str("</g>");
}

fn drift_text(d: Option<&Drift>) -> String {
    match d {
        None => String::new(),
        Some(d) => {
            let (lo, hi) = d.ci();
            format!(
                " - slope {:+.3} {u}/h ({:+.2} %/h), CI95 [{:+.3}, {:+.3}]: {}",
                d.slope,
                100.0 * d.slope / d.mean,
                lo,
                hi,
                d.verdict(),
                u = d.unit
            )
        }
    }
}

fn trend(d: Option<&Drift>) -> Option<Line> {
    d.map(|d| Line {
        name: "least-squares fit".into(),
        colour: "#000000",
        pts: [d.t0_s, d.t1_s]
            .iter()
            .map(|t| (t / 60.0, d.intercept + d.slope * t / 3600.0))
            .collect(),
        dashed: true,
    })
}

fn max_of(v: impl Iterator<Item = f64>) -> f64 {
    v.filter(|x| x.is_finite()).fold(0.0, f64::max)
}

pub fn svg(title: &str, ws: &[Window], drifts: &[Drift], warm_s: f64, target: f64) -> String {
    let xmax = ws.last().map(|w| w.t1 / 60.0).unwrap_or(1.0).max(1e-3);
    let find = |n: &str| drifts.iter().find(|d| d.name == n);
    let series = |f: &dyn Fn(&Window) -> f64| -> Vec<(f64, f64)> {
        ws.iter().map(|w| (w.mid() / 60.0, f(w))).collect()
    };
    let line = |name: &str, colour: &'static str, pts: Vec<(f64, f64)>| Line {
        name: name.into(),
        colour,
        pts,
        dashed: false,
    };
    let mut panels = Vec::new();
    for (name, label, colour, f) in [
        (
            "p50_ms",
            "p50",
            "#1b9e77",
            Window::p50 as fn(&Window) -> f64,
        ),
        ("p99_ms", "p99", "#7570b3", Window::p99),
    ] {
        let d = find(name);
        let mut lines = vec![line(&format!("{label} per window"), colour, series(&f))];
        lines.extend(trend(d));
        panels.push(Panel {
            title: format!("{label} latency (ms){}", drift_text(d)),
            ylabel: "ms",
            ymin: 0.0,
            ymax: nice_max(max_of(ws.iter().map(f))),
            lines,
        });
    }
    let d = find("rss_mib");
    let (lo, hi) = ws
        .iter()
        .map(|w| w.rss_mib)
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    let pad = ((hi - lo) * 0.15).max(0.5);
    // Whole-MiB ticks: five steps of 1, 2, 5, 10, ... MiB from a multiple of the step.
    let (ymin, ymax) = if lo.is_finite() && hi.is_finite() {
        let (a, b) = ((lo - pad).max(0.0), hi + pad);
        let mut step = 1.0;
        let mut i = 0;
        loop {
            let y0 = (a / step).floor() * step;
            if y0 + 5.0 * step >= b {
                break (y0, y0 + 5.0 * step);
            }
            step = [2.0, 5.0, 10.0][i % 3] * 10f64.powi(i as i32 / 3);
            i += 1;
        }
    } else {
        (0.0, 1.0)
    };
    let mut lines = vec![line("RSS (window mean)", "#d95f02", series(&|w| w.rss_mib))];
    lines.extend(trend(d));
    panels.push(Panel {
        title: format!("server RSS (MiB){}", drift_text(d)),
        ylabel: "MiB",
        ymin,
        ymax,
        lines,
    });
    panels.push(Panel {
        title: "server queue depth (scraped)".into(),
        ylabel: "scenes",
        ymin: 0.0,
        ymax: nice_max(max_of(ws.iter().map(|w| w.depth_max)).max(1.0)),
        lines: vec![
            line("max", "#e7298a", series(&|w| w.depth_max)),
            line("mean", "#444444", series(&|w| w.depth_mean)),
        ],
    });
    panels.push(Panel {
        title: "answers/s (OK, by intended send time)".into(),
        ylabel: "req/s",
        ymin: 0.0,
        ymax: nice_max(max_of(ws.iter().map(|w| w.achieved_rps)).max(target) * 1.1),
        lines: vec![
            line("answered OK", "#66a61e", series(&|w| w.achieved_rps)),
            Line {
                name: "target".into(),
                colour: "#999999",
                pts: vec![(0.0, target), (xmax, target)],
                dashed: true,
            },
        ],
    });
    panels.push(Panel {
        title: "host load average (1 min) and server CPU".into(),
        ylabel: "",
        ymin: 0.0,
        ymax: nice_max(max_of(ws.iter().map(|w| w.loadavg.max(w.cpu_cores)))),
        lines: vec![
            line("load average", "#444444", series(&|w| w.loadavg)),
            line("server CPU (cores)", "#d95f02", series(&|w| w.cpu_cores)),
        ],
    });
    let th = H * panels.len() as f64 + 52.0;
    let mut out = format!(
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{th}" viewBox="0 0 {W} {th}"><rect width="100%" height="100%" fill="white"/><text x="{}" y="18" font-family="sans-serif" font-size="14" text-anchor="middle">{}</text><text x="{}" y="34" font-family="sans-serif" font-size="11" text-anchor="middle" fill="#555">grey: warm-up windows (first {} s, excluded from the slopes); dashed: least-squares fit</text><g transform="translate(0,40)">"##,
        W / 2.0,
        esc(title),
        W / 2.0,
        fmt_num(warm_s)
    );
    let n = panels.len();
    for (i, p) in panels.iter().enumerate() {
        draw(&mut out, p, H * i as f64, xmax, warm_s / 60.0, i + 1 == n);
    }
    out.push_str("</g></svg>\n");
    out
}
