//! The soak's plot (soak.svg), drawn with plotters: stacked time-series panels sharing the time
//! axis (minutes): p50 and p99 (log axes), server RSS, queue depth, answers/s and the host's load
//! average with the server's CPU, one point per window; the warm-up windows shaded, and the
//! fitted drift line (dashed) over the windows it was fitted on.
use anyhow::Result;
use plotters::coord::ranged1d::{Ranged, ValueFormatter};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::drift::Drift;
use crate::plot::{
    dashed_line, draw_err, fmt_num, legend, line_with_points, linear_auto, mesh, nice_max, LogAxis,
    COLOURS, FONT,
};
use crate::soak_window::Window;

const W: u32 = 1000;
const H: u32 = 190;
const HEAD: u32 = 52;
const GREY: RGBColor = RGBColor(0x99, 0x99, 0x99);
const NOTE: RGBColor = RGBColor(0x55, 0x55, 0x55);

struct Line {
    name: String,
    colour: RGBColor,
    pts: Vec<(f64, f64)>,
    dashed: bool,
}

enum Axis {
    Log(LogAxis),
    Linear(f64, f64),
}

struct Panel {
    /// Bold, then (after " - ") plain.
    title: String,
    ylabel: &'static str,
    axis: Axis,
    lines: Vec<Line>,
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

/// The fitted line over the windows it was fitted on, sampled finely enough to be drawn right
/// on a log axis too.
fn trend(d: Option<&Drift>) -> Option<Line> {
    d.map(|d| Line {
        name: "least-squares fit".into(),
        colour: BLACK,
        pts: (0..=40)
            .map(|i| {
                let t = d.t0_s + (d.t1_s - d.t0_s) * f64::from(i) / 40.0;
                (t / 60.0, d.intercept + d.slope * t / 3600.0)
            })
            .collect(),
        dashed: true,
    })
}

fn max_of(v: impl Iterator<Item = f64>) -> f64 {
    v.filter(|x| x.is_finite()).fold(0.0, f64::max)
}

/// The RSS axis: whole-MiB ticks, five steps of 1, 2, 5, 10, ... MiB from a multiple of the
/// step, around the measured range.
fn rss_axis(ws: &[Window]) -> (f64, f64) {
    let (lo, hi) = ws
        .iter()
        .map(|w| w.rss_mib)
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.15).max(0.5);
    let (a, b) = ((lo - pad).max(0.0), hi + pad);
    let mut step = 1.0;
    let mut i = 0;
    loop {
        let y0 = (a / step).floor() * step;
        if y0 + 5.0 * step >= b {
            return (y0, y0 + 5.0 * step);
        }
        step = [2.0, 5.0, 10.0][i % 3] * 10f64.powi(i as i32 / 3);
        i += 1;
    }
}

/// One panel: its title row, then the chart, with `y` as its vertical axis.
#[allow(clippy::too_many_arguments)]
fn draw<DB: DrawingBackend, Y>(
    area: &DrawingArea<DB, Shift>,
    p: &Panel,
    y: Y,
    (ylo, yhi): (f64, f64),
    log: bool,
    xmax: f64,
    shade_to: f64,
    last: bool,
) -> Result<()>
where
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let (head, tail) = p.title.split_once(" - ").unwrap_or((&p.title, ""));
    let bold = (FONT, 15, FontStyle::Bold).into_font();
    area.draw_text(head, &bold.color(&BLACK), (64, 6))
        .map_err(draw_err)?;
    let (w, _) = area
        .estimate_text_size(head, &TextStyle::from(bold.clone()))
        .map_err(draw_err)?;
    area.draw_text(
        tail,
        &(FONT, 14).into_font().color(&RGBColor(0x33, 0x33, 0x33)),
        (64 + w as i32 + 8, 7),
    )
    .map_err(draw_err)?;
    let mut chart = ChartBuilder::on(area)
        .margin_top(24)
        .margin_right(16)
        .margin_bottom(4)
        .x_label_area_size(if last { 40 } else { 20 })
        .y_label_area_size(64)
        .build_cartesian_2d(linear_auto(0.0, xmax, 10), y)
        .map_err(draw_err)?;
    if shade_to > 0.0 {
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(0.0, ylo), (shade_to.min(xmax), yhi)],
                RGBColor(0xee, 0xee, 0xee).filled(),
            )))
            .map_err(draw_err)?;
    }
    mesh(
        &mut chart,
        if last { "minutes since the start" } else { "" },
        p.ylabel,
    )?;
    for l in &p.lines {
        // A log axis has no place for 0: such a window is a gap.
        let pts: Vec<(f64, f64)> = l
            .pts
            .iter()
            .map(|&(x, v)| (x, if log && v <= 0.0 { f64::NAN } else { v }))
            .collect();
        if l.dashed {
            dashed_line(&mut chart, &l.name, l.colour, pts)?;
        } else {
            line_with_points(&mut chart, &l.name, l.colour, &pts, false)?;
        }
    }
    legend(&mut chart, SeriesLabelPosition::UpperRight)
}

pub fn svg(
    title: &str,
    ws: &[Window],
    drifts: &[Drift],
    warm_s: f64,
    target: f64,
) -> Result<String> {
    let xmax = ws.last().map(|w| w.t1 / 60.0).unwrap_or(1.0).max(1e-3);
    let find = |n: &str| drifts.iter().find(|d| d.name == n);
    let series = |f: &dyn Fn(&Window) -> f64| -> Vec<(f64, f64)> {
        ws.iter().map(|w| (w.mid() / 60.0, f(w))).collect()
    };
    let line = |name: &str, colour: RGBColor, pts: Vec<(f64, f64)>| Line {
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
            COLOURS[0],
            Window::p50 as fn(&Window) -> f64,
        ),
        ("p99_ms", "p99", COLOURS[2], Window::p99),
    ] {
        let d = find(name);
        let mut lines = vec![line(&format!("{label} per window"), colour, series(&f))];
        lines.extend(trend(d));
        panels.push(Panel {
            title: format!("{label} latency (ms, log scale){}", drift_text(d)),
            ylabel: "ms",
            axis: Axis::Log(LogAxis::over(ws.iter().map(f))),
            lines,
        });
    }
    let d = find("rss_mib");
    let (ymin, ymax) = rss_axis(ws);
    let mut lines = vec![line(
        "RSS (window mean)",
        COLOURS[1],
        series(&|w| w.rss_mib),
    )];
    lines.extend(trend(d));
    panels.push(Panel {
        title: format!("server RSS (MiB){}", drift_text(d)),
        ylabel: "MiB",
        axis: Axis::Linear(ymin, ymax),
        lines,
    });
    panels.push(Panel {
        title: "server queue depth (scraped)".into(),
        ylabel: "scenes",
        axis: Axis::Linear(
            0.0,
            nice_max(max_of(ws.iter().map(|w| w.depth_max)).max(1.0)),
        ),
        lines: vec![
            line("max", COLOURS[3], series(&|w| w.depth_max)),
            line("mean", COLOURS[5], series(&|w| w.depth_mean)),
        ],
    });
    panels.push(Panel {
        title: "answers/s (OK, by intended send time)".into(),
        ylabel: "req/s",
        axis: Axis::Linear(
            0.0,
            nice_max(max_of(ws.iter().map(|w| w.achieved_rps)).max(target) * 1.1),
        ),
        lines: vec![
            line("answered OK", COLOURS[4], series(&|w| w.achieved_rps)),
            Line {
                name: "target".into(),
                colour: GREY,
                pts: vec![(0.0, target), (xmax, target)],
                dashed: true,
            },
        ],
    });
    panels.push(Panel {
        title: "host load average (1 min) and server CPU".into(),
        ylabel: "",
        axis: Axis::Linear(
            0.0,
            nice_max(max_of(ws.iter().map(|w| w.loadavg.max(w.cpu_cores)))),
        ),
        lines: vec![
            line("load average", COLOURS[5], series(&|w| w.loadavg)),
            line("server CPU (cores)", COLOURS[1], series(&|w| w.cpu_cores)),
        ],
    });
    let n = panels.len();
    let mut out = String::new();
    {
        let root =
            SVGBackend::with_string(&mut out, (W, H * n as u32 + HEAD + 20)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let (head, body) = root.split_vertically(HEAD);
        let centre = |size, colour: &'static RGBColor| {
            TextStyle::from((FONT, size).into_font())
                .color(colour)
                .pos(Pos::new(HPos::Center, VPos::Top))
        };
        head.draw_text(title, &centre(18, &BLACK), (W as i32 / 2, 6))
            .map_err(draw_err)?;
        head.draw_text(
            &format!(
                "grey: warm-up windows (first {} s, excluded from the slopes); dashed: least-squares fit",
                fmt_num(warm_s)
            ),
            &centre(13, &NOTE),
            (W as i32 / 2, 30),
        )
        .map_err(draw_err)?;
        let areas = body.split_evenly((n, 1));
        for (i, (area, p)) in areas.iter().zip(&panels).enumerate() {
            let (shade, last) = (warm_s / 60.0, i + 1 == n);
            match &p.axis {
                Axis::Log(a) => draw(area, p, a.coord(), (a.lo, a.hi), true, xmax, shade, last)?,
                Axis::Linear(lo, hi) => draw(
                    area,
                    p,
                    linear_auto(*lo, *hi, 5),
                    (*lo, *hi),
                    false,
                    xmax,
                    shade,
                    last,
                )?,
            }
        }
        root.present().map_err(draw_err)?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use serde_json::json;

    use super::*;
    use crate::plot::tests::svg_texts;
    use crate::soak_analysis::drifts;

    #[test]
    fn soak_plot_has_log_latency_panels_fits_and_legends() {
        // 12 windows of 10 s, the first two warm-up; p99 from 20 to 2000 ms; a gap at window 5.
        let ws: Vec<Window> = (0..12)
            .map(|i| {
                let p50 = if i == 5 { None } else { Some(5.0 + i as f64) };
                Window::from_json(&json!({
                    "window": i, "t_start_s": 10 * i, "t_end_s": 10 * (i + 1), "warmup": i < 2,
                    "latency_ms": {"p50": p50, "p99": 20.0 * 1.5f64.powi(i)},
                    "achieved_rps": 99.0, "host_loadavg_1m": 1.5,
                    "server": {"rss_mib": 80.0 + i as f64 * 0.1, "queue_depth_mean": 0.5,
                               "queue_depth_max": 3, "cpu_cores": 0.7},
                }))
            })
            .collect();
        let ds = drifts(&ws, 5.0, 1.0, 1);
        assert_eq!(ds.len(), 3);
        let svg = svg("soak title", &ws, &ds, 20.0, 100.0).unwrap();
        let texts = svg_texts(&svg);
        let has = |s: &str| texts.iter().any(|t| t == s);
        for s in [
            "soak title",
            "grey: warm-up windows (first 20 s, excluded from the slopes); dashed: least-squares fit",
            "p50 latency (ms, log scale)",
            "p99 latency (ms, log scale)",
            "server RSS (MiB)",
            "server queue depth (scraped)",
            "answers/s (OK, by intended send time)",
            "host load average (1 min) and server CPU",
            "p50 per window",
            "p99 per window",
            "RSS (window mean)",
            "answered OK",
            "target",
            "load average",
            "server CPU (cores)",
            "minutes since the start",
        ] {
            assert!(has(s), "{s:?} not in {texts:?}");
        }
        assert_eq!(
            texts.iter().filter(|t| *t == "least-squares fit").count(),
            3
        );
        assert!(texts
            .iter()
            .any(|t| t.starts_with("slope +") && t.ends_with("drift up")));
        // The p99 panel's log axis: 10 to 2000 ms, its decades labelled.
        for tick in ["10", "100", "1000"] {
            assert!(has(tick), "{tick}");
        }
        assert!(!has("1500"), "a linear axis's tick");
        // The p50 line has a gap: two runs, of 5 and 6 windows.
        let doc = roxmltree::Document::parse(&svg).unwrap();
        let mut runs: Vec<usize> = doc
            .descendants()
            .filter(|n| n.attribute("stroke") == Some("#1B9E77"))
            .map(|n| n.attribute("points").unwrap().split_whitespace().count())
            .filter(|&n| n > 2)
            .collect();
        runs.sort();
        assert_eq!(runs, vec![5, 6]);
        // The warm-up shading.
        assert!(svg.contains(r##"fill="#EEEEEE""##));
    }
}
