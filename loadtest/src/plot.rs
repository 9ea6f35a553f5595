//! The sweep's plot (plot.svg), drawn with plotters: one panel per load level with latency
//! against K on a log axis (a line per percentile, the same axis in every panel, so K = 1's
//! tail reads next to K = 4's seconds), and a last panel with throughput against the load (a
//! line per K). Also the helpers the soak's plot shares (soak_plot.rs): colours, the log
//! axis's ticks and the number format of the labels.
use std::ops::Range;

use anyhow::{anyhow, Result};
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged, ValueFormatter};
use plotters::coord::types::RangedCoordf64;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

pub struct PointData {
    pub k: u32,
    pub load: f64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub p999: f64,
    pub max: f64,
    pub throughput: f64,
}

/// Colour-blind-safe (Dark2) line colours.
pub(crate) const COLOURS: [RGBColor; 6] = [
    RGBColor(0x1b, 0x9e, 0x77),
    RGBColor(0xd9, 0x5f, 0x02),
    RGBColor(0x75, 0x70, 0xb3),
    RGBColor(0xe7, 0x29, 0x8a),
    RGBColor(0x66, 0xa6, 0x1e),
    RGBColor(0x44, 0x44, 0x44),
];
pub(crate) const FONT: &str = "sans-serif";
const PANEL_W: u32 = 400;
const PANEL_H: u32 = 300;
const TITLE_H: u32 = 34;
/// A latency line: its name, colour and value.
type Percentile = (&'static str, RGBColor, fn(&PointData) -> f64);
const LEGEND_H: u32 = 24;

/// A plotters drawing error as an `anyhow` error.
pub(crate) fn draw_err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("drawing the plot: {e}")
}

/// The smallest of 1, 2, 2.5, 5, 10 x 10^n at or above `v` (1 for nothing to show).
pub(crate) fn nice_max(v: f64) -> f64 {
    if v.is_nan() || v <= 0.0 {
        return 1.0;
    }
    let e = 10f64.powf(v.log10().floor());
    for m in [1.0, 2.0, 2.5, 5.0, 10.0] {
        if m * e >= v {
            return m * e;
        }
    }
    10.0 * e
}

/// A tick label: whole numbers as such, else up to three significant digits.
pub(crate) fn fmt_num(v: f64) -> String {
    // (-0.0 + 0.0 is 0.0: no "-0" label.)
    let v = v + 0.0;
    if v == v.round() && v.abs() < 1e9 {
        format!("{v:.0}")
    } else if v.abs() >= 10.0 {
        format!("{v:.1}")
    } else {
        let s = format!(
            "{:.*}",
            (2 - v.abs().log10().floor() as i32).max(0) as usize,
            v
        );
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    }
}

/// A log axis over the positive finite `values`: the range, widened to a 1-2-5 step, and its
/// labelled (bold) and grid-only (light) ticks: powers of ten, else 1-2-5, else 1..9 per
/// decade, whichever gives three to nine labels.
pub(crate) struct LogAxis {
    pub lo: f64,
    pub hi: f64,
    pub bold: Vec<f64>,
    pub light: Vec<f64>,
}

impl LogAxis {
    pub fn over(values: impl Iterator<Item = f64>) -> LogAxis {
        let (mut lo, mut hi) = values
            .filter(|v| v.is_finite() && *v > 0.0)
            .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
        if !lo.is_finite() {
            (lo, hi) = (1.0, 10.0);
        }
        // The values m x 10^n in [a, b] (a > 0); a negative n divides, so that 3 x 10^-1 is
        // the 0.3 its label says.
        let steps = |ms: &[f64], a: f64, b: f64| -> Vec<f64> {
            let mut out = Vec::new();
            let mut n = a.log10().floor() as i32 - 1;
            while n <= b.log10().ceil() as i32 {
                for m in ms {
                    let v = if n >= 0 {
                        m * 10f64.powi(n)
                    } else {
                        m / 10f64.powi(-n)
                    };
                    if v >= a * (1.0 - 1e-9) && v <= b * (1.0 + 1e-9) {
                        out.push(v);
                    }
                }
                n += 1;
            }
            out
        };
        let one_two_five = [1.0, 2.0, 5.0];
        // The range: the 1-2-5 values just outside [lo / 1.1, hi * 1.1].
        let (a, b) = (lo / 1.1, hi * 1.1);
        let ea = 10f64.powf(a.log10().floor());
        let lo = [5.0, 2.0, 1.0]
            .iter()
            .map(|m| m * ea)
            .find(|v| *v <= a)
            .unwrap_or(ea);
        let eb = 10f64.powf(b.log10().floor());
        let hi = [1.0, 2.0, 5.0, 10.0]
            .iter()
            .map(|m| m * eb)
            .find(|v| *v >= b)
            .unwrap_or(10.0 * eb);
        let nines: Vec<f64> = (1..10).map(f64::from).collect();
        let mut bold = steps(&[1.0], lo, hi);
        if bold.len() < 3 {
            bold = steps(&one_two_five, lo, hi);
        }
        if bold.len() < 3 {
            bold = steps(&nines, lo, hi);
        }
        let light = steps(&nines, lo, hi)
            .into_iter()
            .filter(|v| !bold.iter().any(|b| (b / v - 1.0).abs() < 1e-9))
            .collect();
        LogAxis {
            lo,
            hi,
            bold,
            light,
        }
    }

    /// The coordinate: log scale with exactly these ticks.
    pub fn coord(&self) -> Ticked<LogCoord<f64>> {
        Ticked {
            inner: (self.lo..self.hi).log_scale().into(),
            bold: self.bold.clone(),
            light: self.light.clone(),
        }
    }
}

/// An axis with the ticks given: `inner` maps, `bold` ticks are labelled (and bold grid lines),
/// `light` ones only light grid lines. (plotters' own `WithKeyPoints` loses the label
/// formatting of a linear f64 axis.)
pub(crate) struct Ticked<R> {
    inner: R,
    bold: Vec<f64>,
    light: Vec<f64>,
}

impl<R: Ranged<ValueType = f64>> Ranged for Ticked<R> {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(v, limit)
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            self.light.clone()
        } else {
            self.bold.clone()
        }
    }

    fn range(&self) -> Range<f64> {
        self.inner.range()
    }

    fn axis_pixel_range(&self, limit: (i32, i32)) -> Range<i32> {
        self.inner.axis_pixel_range(limit)
    }
}

/// A linear axis over [lo, hi] with these labelled ticks.
pub(crate) fn linear(lo: f64, hi: f64, ticks: Vec<f64>) -> Ticked<RangedCoordf64> {
    Ticked {
        inner: (lo..hi).into(),
        bold: ticks,
        light: Vec::new(),
    }
}

/// A linear axis over [lo, hi] with ticks at 1, 2, 2.5 or 5 x 10^n, at most `n` steps.
pub(crate) fn linear_auto(lo: f64, hi: f64, n: usize) -> Ticked<RangedCoordf64> {
    linear(lo, hi, linear_ticks(lo, hi, n))
}

/// Linear ticks at 1, 2, 2.5 or 5 x 10^n giving at most `n` steps over [lo, hi].
pub(crate) fn linear_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / n as f64;
    let e = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * e)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * e);
    let mut out = Vec::new();
    let mut i = (lo / step - 1e-9).ceil();
    while i * step <= hi + step * 1e-9 {
        out.push(i * step);
        i += 1.0;
    }
    out
}

/// Lines with gaps: the runs of finite points (a NaN ends a run).
pub(crate) fn runs(pts: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
    for &(x, y) in pts {
        if x.is_finite() && y.is_finite() {
            out.last_mut().unwrap().push((x, y));
        } else if !out.last().unwrap().is_empty() {
            out.push(Vec::new());
        }
    }
    out.retain(|r| !r.is_empty());
    out
}

/// Draws `pts` (gaps split the line) as a labelled line with a dot per point.
pub(crate) fn line_with_points<DB, X, Y>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<X, Y>>,
    name: &str,
    colour: RGBColor,
    pts: &[(f64, f64)],
    dots: bool,
) -> Result<()>
where
    DB: DrawingBackend,
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    for (i, run) in runs(pts).into_iter().enumerate() {
        let s = chart
            .draw_series(LineSeries::new(run.iter().copied(), colour.stroke_width(2)))
            .map_err(draw_err)?;
        if i == 0 {
            s.label(name).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(2))
            });
        }
        if dots {
            chart
                .draw_series(PointSeries::of_element(
                    run.iter().copied(),
                    3,
                    colour.filled(),
                    &|c, s, st| Circle::new(c, s, st),
                ))
                .map_err(draw_err)?;
        }
    }
    Ok(())
}

/// Draws a dashed, labelled line.
pub(crate) fn dashed_line<DB, X, Y>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<X, Y>>,
    name: &str,
    colour: RGBColor,
    pts: Vec<(f64, f64)>,
) -> Result<()>
where
    DB: DrawingBackend,
    X: Ranged<ValueType = f64>,
    Y: Ranged<ValueType = f64>,
{
    let style = colour.stroke_width(2);
    chart
        .draw_series(DashedLineSeries::new(pts, 6, 4, style))
        .map_err(draw_err)?
        .label(name)
        .legend(move |(x, y)| DashedPathElement::new(vec![(x, y), (x + 18, y)], 5, 3, style));
    Ok(())
}

/// The legend: top left or right of the plot, over a white box.
pub(crate) fn legend<'a, DB, X, Y>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
    at: SeriesLabelPosition,
) -> Result<()>
where
    DB: DrawingBackend + 'a,
    X: Ranged,
    Y: Ranged,
{
    chart
        .configure_series_labels()
        .position(at)
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(0x99, 0x99, 0x99))
        .label_font((FONT, 13))
        .legend_area_size(24)
        .draw()
        .map_err(draw_err)?;
    Ok(())
}

/// A legend in one row, centred in `area`: `lead`, then a line and a name per entry.
pub(crate) fn legend_row<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    lead: &str,
    entries: &[(&str, RGBColor)],
) -> Result<()> {
    let font = (FONT, 14).into_font();
    let style = TextStyle::from(font.clone())
        .color(&BLACK)
        .pos(Pos::new(HPos::Left, VPos::Center));
    let width = |t: &str| -> Result<i32> {
        Ok(area.estimate_text_size(t, &style).map_err(draw_err)?.0 as i32)
    };
    let mut total = width(lead)? + 12;
    for (name, _) in entries {
        total += 24 + width(name)? + 18;
    }
    let (w, h) = area.dim_in_pixel();
    let y = h as i32 / 2;
    let mut x = (w as i32 - total).max(0) / 2;
    area.draw_text(lead, &style, (x, y)).map_err(draw_err)?;
    x += width(lead)? + 12;
    for (name, colour) in entries {
        area.draw(&PathElement::new(
            vec![(x, y), (x + 18, y)],
            colour.stroke_width(2),
        ))
        .map_err(draw_err)?;
        area.draw(&Circle::new((x + 9, y), 3, colour.filled()))
            .map_err(draw_err)?;
        area.draw_text(name, &style, (x + 24, y))
            .map_err(draw_err)?;
        x += 24 + width(name)? + 18;
    }
    Ok(())
}

/// The axes, grid and labels of a chart with the tick labels in `fmt_num` (an empty axis name
/// is left out).
pub(crate) fn mesh<DB, X, Y>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<X, Y>>,
    xlabel: &str,
    ylabel: &str,
) -> Result<()>
where
    DB: DrawingBackend,
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let mut m = chart.configure_mesh();
    if !xlabel.is_empty() {
        m.x_desc(xlabel);
    }
    if !ylabel.is_empty() {
        m.y_desc(ylabel);
    }
    m.x_label_formatter(&|v| fmt_num(*v))
        .y_label_formatter(&|v| fmt_num(*v))
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 14))
        .bold_line_style(RGBColor(0xdd, 0xdd, 0xdd))
        .light_line_style(RGBColor(0xf0, 0xf0, 0xf0))
        .axis_style(RGBColor(0x99, 0x99, 0x99))
        .draw()
        .map_err(draw_err)?;
    Ok(())
}

/// plot.svg: `title` over the panels; `load_label` names the load axis; `diagonal` draws the
/// answers = offered line in the throughput panel (open loop: the rate is requests/s).
pub fn svg(title: &str, load_label: &str, pts: &[PointData], diagonal: bool) -> Result<String> {
    let mut loads: Vec<f64> = pts.iter().map(|p| p.load).collect();
    loads.sort_by(f64::total_cmp);
    loads.dedup();
    let mut ks: Vec<u32> = pts.iter().map(|p| p.k).collect();
    ks.sort();
    ks.dedup();
    let lat = LogAxis::over(
        pts.iter()
            .flat_map(|p| [p.p50, p.p90, p.p99, p.p999, p.max]),
    );
    let kx: Vec<f64> = ks.iter().map(|&k| f64::from(k)).collect();
    let (k0, k1) = match (kx.first(), kx.last()) {
        (Some(&a), Some(&b)) => (a - 0.3, b + 0.3),
        _ => (0.5, 1.5),
    };
    let n = loads.len() + 1;
    let cols = n.min(3);
    let rows = n.div_ceil(cols);
    let size = (
        PANEL_W * cols as u32,
        PANEL_H * rows as u32 + TITLE_H + LEGEND_H,
    );
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, size).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let root = root.titled(title, (FONT, 18)).map_err(draw_err)?;
        let (key, body) = root.split_vertically(LEGEND_H);
        let areas = body.split_evenly((rows, cols));
        let percentiles: [Percentile; 5] = [
            ("p50", COLOURS[0], |p| p.p50),
            ("p90", COLOURS[1], |p| p.p90),
            ("p99", COLOURS[2], |p| p.p99),
            ("p99.9", COLOURS[3], |p| p.p999),
            ("max", COLOURS[5], |p| p.max),
        ];
        // One legend for the latency panels (the same lines in each), in a row of its own.
        let entries: Vec<(&str, RGBColor)> = percentiles.iter().map(|p| (p.0, p.1)).collect();
        legend_row(&key, "latency panels:", &entries)?;
        for (area, &l) in areas.iter().zip(&loads) {
            let mut chart = ChartBuilder::on(area)
                .caption(
                    format!("latency vs K at {load_label} {}", fmt_num(l)),
                    (FONT, 15, FontStyle::Bold),
                )
                .margin(8)
                .x_label_area_size(40)
                .y_label_area_size(58)
                .build_cartesian_2d(linear(k0, k1, kx.clone()), lat.coord())
                .map_err(draw_err)?;
            mesh(&mut chart, "iterations K", "latency (ms, log scale)")?;
            let mut at: Vec<&PointData> = pts.iter().filter(|p| p.load == l).collect();
            at.sort_by_key(|p| p.k);
            for (name, colour, f) in percentiles {
                let line: Vec<(f64, f64)> = at.iter().map(|p| (f64::from(p.k), f(p))).collect();
                line_with_points(&mut chart, name, colour, &line, true)?;
            }
        }
        let xmax = loads.last().copied().unwrap_or(1.0) * 1.05;
        let ymax = nice_max(
            pts.iter()
                .map(|p| p.throughput.max(if diagonal { p.load } else { 0.0 }))
                .filter(|v| v.is_finite())
                .fold(0.0, f64::max),
        );
        let area = &areas[loads.len()];
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!("throughput vs {load_label}"),
                (FONT, 15, FontStyle::Bold),
            )
            .margin(8)
            .margin_right(16)
            .x_label_area_size(40)
            .y_label_area_size(58)
            .build_cartesian_2d(linear_auto(0.0, xmax, 6), linear_auto(0.0, ymax, 5))
            .map_err(draw_err)?;
        mesh(&mut chart, load_label, "answers/s")?;
        if diagonal {
            dashed_line(
                &mut chart,
                "all answered",
                RGBColor(0x99, 0x99, 0x99),
                vec![(0.0, 0.0), (xmax.min(ymax), xmax.min(ymax))],
            )?;
        }
        for (i, &k) in ks.iter().enumerate() {
            let mut line: Vec<(f64, f64)> = pts
                .iter()
                .filter(|p| p.k == k)
                .map(|p| (p.load, p.throughput))
                .collect();
            line.sort_by(|a, b| a.0.total_cmp(&b.0));
            line_with_points(
                &mut chart,
                &format!("K={k}"),
                COLOURS[i % COLOURS.len()],
                &line,
                true,
            )?;
        }
        legend(&mut chart, SeriesLabelPosition::UpperLeft)?;
        root.present().map_err(draw_err)?;
    }
    Ok(out)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The text of every <text> element of a well-formed SVG document.
    pub(crate) fn svg_texts(svg: &str) -> Vec<String> {
        let doc = roxmltree::Document::parse(svg).expect("the plot is well-formed XML");
        assert_eq!(doc.root_element().tag_name().name(), "svg");
        doc.descendants()
            .filter(|n| n.tag_name().name() == "text")
            .map(|n| n.text().unwrap_or("").trim().to_string())
            .collect()
    }

    fn pt(k: u32, load: f64, p50: f64, throughput: f64) -> PointData {
        PointData {
            k,
            load,
            p50,
            p90: p50 * 2.0,
            p99: p50 * 4.0,
            p999: p50 * 5.0,
            max: p50 * 6.0,
            throughput,
        }
    }

    #[test]
    fn log_axis_ticks() {
        let a = LogAxis::over([26.0, 6287.0].into_iter());
        assert_eq!((a.lo, a.hi), (20.0, 10000.0));
        assert_eq!(a.bold, vec![100.0, 1000.0, 10000.0]);
        assert!(a.light.contains(&20.0) && a.light.contains(&5000.0) && !a.light.contains(&100.0));
        // A narrow range still gets three labels.
        let a = LogAxis::over([6.1, 14.7, f64::NAN, 0.0].into_iter());
        assert_eq!((a.lo, a.hi), (5.0, 20.0));
        assert_eq!(a.bold, vec![5.0, 10.0, 20.0]);
        let a = LogAxis::over([0.31, 0.42].into_iter());
        assert_eq!((a.lo, a.hi), (0.2, 0.5));
        assert_eq!(a.bold, vec![0.2, 0.3, 0.4, 0.5]);
        assert_eq!(fmt_num(0.3), "0.3");
        assert_eq!(fmt_num(2.5), "2.5");
        assert_eq!(fmt_num(12.25), "12.2");
        assert_eq!(fmt_num(1000.0), "1000");
        assert_eq!(fmt_num(-0.0), "0");
        assert_eq!(linear_ticks(0.0, 21.0, 6), vec![0.0, 5.0, 10.0, 15.0, 20.0]);
    }

    #[test]
    fn sweep_plot_has_log_latency_panels_and_throughput() {
        // K = 1 in milliseconds, K = 4 in seconds.
        let mut pts = Vec::new();
        for (k, base) in [(1, 20.0), (2, 60.0), (4, 1500.0)] {
            for (l, f) in [(5.0, 1.0), (20.0, 2.0)] {
                pts.push(pt(k, l, base * f, l.min(30.0 / f64::from(k))));
            }
        }
        let svg = svg("sweep title", "offered rate (req/s)", &pts, true).unwrap();
        let texts = svg_texts(&svg);
        let has = |s: &str| texts.iter().any(|t| t == s);
        for s in [
            "sweep title",
            "latency vs K at offered rate (req/s) 5",
            "latency vs K at offered rate (req/s) 20",
            "throughput vs offered rate (req/s)",
            "iterations K",
            "latency (ms, log scale)",
            "answers/s",
            "p50",
            "p90",
            "p99",
            "p99.9",
            "max",
            "K=1",
            "K=2",
            "K=4",
            "all answered",
        ] {
            assert!(has(s), "{s:?} not in {texts:?}");
        }
        // The log axis: 10 ms to 20 s (p50 of K = 1 at 5 req/s is 20 ms, max of K = 4 at
        // 20 req/s is 18 s), its decades labelled in both latency panels.
        for tick in ["100", "1000", "10000"] {
            assert_eq!(texts.iter().filter(|t| *t == tick).count(), 2, "{tick}");
        }
        assert!(!has("5000"), "a linear axis's tick");
        // A line per percentile per panel through the three Ks (the grid, axes, legends and
        // dashes are two-point lines), and a dot per point (and per entry of the legend row).
        let doc = roxmltree::Document::parse(&svg).unwrap();
        let three_point_lines = doc
            .descendants()
            .filter(|n| n.tag_name().name() == "polyline")
            .filter(|n| n.attribute("points").unwrap().split_whitespace().count() == 3)
            .count();
        assert_eq!(three_point_lines, 5 * 2);
        assert_eq!(svg.matches("<circle").count(), 5 * 3 * 2 + 3 * 2 + 5);
    }

    #[test]
    fn closed_loop_without_answers_still_draws() {
        let mut p = pt(1, 4.0, f64::NAN, 0.0);
        p.max = f64::NAN;
        let svg = svg("empty", "concurrency", &[p], false).unwrap();
        let texts = svg_texts(&svg);
        assert!(texts.iter().any(|t| t == "throughput vs concurrency"));
        assert!(!texts.iter().any(|t| t == "all answered"));
    }
}
