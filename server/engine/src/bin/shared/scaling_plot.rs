//! scaling-bench's outputs: the markdown tables and the log-log plot (plotters).

use super::Point;
use plotters::prelude::*;

/// A paired comparison: the geometric-mean ratio (off / on) and its 95 % interval.
pub struct Paired {
    pub model: String,
    pub batch: usize,
    pub k: usize,
    pub trials: usize,
    pub ratio: f64,
    pub lo: f64,
    pub hi: f64,
}

/// Student's t at 97.5 % for `df` degrees of freedom (a table; 1.96 beyond 120).
fn t975(df: usize) -> f64 {
    const T: [(usize, f64); 9] = [
        (5, 2.571),
        (10, 2.228),
        (15, 2.131),
        (20, 2.086),
        (30, 2.042),
        (40, 2.021),
        (60, 2.000),
        (120, 1.980),
        (usize::MAX, 1.960),
    ];
    T.iter().find(|(d, _)| df <= *d).map_or(1.96, |&(_, t)| t)
}

impl Paired {
    pub fn from_logs(model: &str, batch: usize, k: usize, logs: &[f64]) -> Paired {
        let n = logs.len() as f64;
        let mean = logs.iter().sum::<f64>() / n;
        let var = logs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
        let half = t975(logs.len() - 1) * (var / n).sqrt();
        Paired {
            model: model.into(),
            batch,
            k,
            trials: logs.len(),
            ratio: mean.exp(),
            lo: (mean - half).exp(),
            hi: (mean + half).exp(),
        }
    }
}

/// The paired comparisons as a table.
pub fn paired_markdown(pairs: &[Paired]) -> String {
    if pairs.is_empty() {
        return String::new();
    }
    let mut md = String::from(
        "The same saving as a paired comparison (the claim; the table above is one timing per \
         point): per pair the median of 5 calls with the elite copies skipped and 5 without, \
         in alternating order; speed-up = without / with, geometric mean with its 95 % t \
         interval:\n\n| model | batch | K | pairs | speed-up | 95 % interval |\n|---|---|---|---|---|---|\n",
    );
    for p in pairs {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {:.3}x | [{:.3}, {:.3}] |\n",
            p.model, p.batch, p.k, p.trials, p.ratio, p.lo, p.hi
        ));
    }
    md.push('\n');
    md
}

fn find<'a>(pts: &'a [Point], model: &str, b: usize, k: usize, reuse: bool) -> Option<&'a Point> {
    pts.iter()
        .find(|p| p.model == model && p.batch == b && p.k == k && p.reuse == reuse)
}

fn models(pts: &[Point]) -> Vec<(String, usize)> {
    let mut out: Vec<(String, usize)> = Vec::new();
    for p in pts {
        if !out.iter().any(|(m, _)| *m == p.model) {
            out.push((p.model.clone(), p.n));
        }
    }
    out
}

fn ks(pts: &[Point]) -> Vec<usize> {
    let mut k: Vec<usize> = pts.iter().map(|p| p.k).collect();
    k.sort_unstable();
    k.dedup();
    k
}

/// The three tables: ms/scene by batch, what a doubling costs, and the elite copies' saving.
pub fn markdown(
    pts: &[Point],
    machine: &str,
    before: &str,
    after: &str,
    batches: &[usize],
) -> String {
    let mut md = String::new();
    md.push_str("## How cost grows: batch, K and N (CPU backend, f32)\n\n");
    md.push_str(&format!(
        "Machine: {machine}. Load average (1, 5, 15 min) before / after: {before} / {after}. \
         One run of `scaling-bench` (command in `src/bin/scaling_bench.rs`); each point is the \
         fastest call of the best sweep; synthetic scenes, balanced preference, default M.\n\n"
    ));
    md.push_str("ms per scene (elite copies skipped, as served):\n\n| model (N) | K |");
    for b in batches {
        md.push_str(&format!(" batch {b} |"));
    }
    md.push_str("\n|---|---|");
    md.push_str(&"---|".repeat(batches.len()));
    md.push('\n');
    for (m, n) in models(pts) {
        for k in ks(pts) {
            md.push_str(&format!("| {m} ({n}) | {k} |"));
            for &b in batches {
                let v =
                    find(pts, &m, b, k, true).map_or("-".into(), |p| format!("{:.2}", p.ms_scene));
                md.push_str(&format!(" {v} |"));
            }
            md.push('\n');
        }
    }
    md.push_str(
        "\nWhat a doubling costs (ratios of per-scene times in the table above; batch: the \
         per-scene time at 2b over b, the geometric mean over the batches; K: the time at K = 4 \
         over K = 2 at batch 8; N: the paper's time over the demo's at the same K, batch 8):\n\n\
         | model | doubling the batch (per scene) | doubling K (2 to 4), batch 8 |\n|---|---|---|\n",
    );
    for (m, _) in models(pts) {
        let mut logs = Vec::new();
        for k in ks(pts) {
            for w in batches.windows(2).filter(|w| w[1] == 2 * w[0]) {
                if let (Some(x), Some(y)) =
                    (find(pts, &m, w[0], k, true), find(pts, &m, w[1], k, true))
                {
                    logs.push((y.ms_scene / x.ms_scene).ln());
                }
            }
        }
        let batch = if logs.is_empty() {
            "-".into()
        } else {
            format!(
                "{:.2}x",
                (logs.iter().sum::<f64>() / logs.len() as f64).exp()
            )
        };
        let kk = match (find(pts, &m, 8, 2, true), find(pts, &m, 8, 4, true)) {
            (Some(a), Some(b)) => format!("{:.2}x", b.ms_scene / a.ms_scene),
            _ => "-".into(),
        };
        md.push_str(&format!("| {m} | {batch} | {kk} |\n"));
    }
    let ms = models(pts);
    if let [(a, na), (b, nb), ..] = ms.as_slice() {
        md.push_str(&format!(
            "\nN: {b} (N = {nb}) over {a} (N = {na}) at batch 8, per scene (the models differ in \
             width too, so this is the two shipped sizes, not N alone):"
        ));
        for k in ks(pts) {
            if let (Some(x), Some(y)) = (find(pts, a, 8, k, true), find(pts, b, 8, k, true)) {
                md.push_str(&format!(" K = {k}: {:.1}x;", y.ms_scene / x.ms_scene));
            }
        }
        md.push_str("\n\n");
    }
    let skipped: Vec<&Point> = pts.iter().filter(|p| !p.reuse).collect();
    if !skipped.is_empty() {
        md.push_str(
            "Elite copies skipped (issue 36): the same loop with the network run for the elite \
             slots too (`Engine::set_reuse_elites(false)`, the previous behaviour; answers \
             identical, `tests/elite_reuse.rs`), timed alternately with it in the same run; \
             speed-up = without / with:\n\n| model | batch | K | with ms/scene | without ms/scene | speed-up |\n|---|---|---|---|---|---|\n",
        );
        for off in skipped {
            if let Some(on) = find(pts, &off.model, off.batch, off.k, true) {
                md.push_str(&format!(
                    "| {} | {} | {} | {:.3} | {:.3} | {:.3}x |\n",
                    off.model,
                    off.batch,
                    off.k,
                    on.ms_scene,
                    off.ms_scene,
                    off.ms_scene / on.ms_scene
                ));
            }
        }
        md.push('\n');
    }
    md
}

/// ms/scene against batch, log-log, one line per model and K.
pub fn svg(pts: &[Point], machine: &str, path: &str) -> Result<(), Box<dyn std::error::Error>> {
    let on: Vec<&Point> = pts.iter().filter(|p| p.reuse).collect();
    let (xmax, ymin, ymax) = on
        .iter()
        .fold((1usize, f64::INFINITY, 0f64), |(x, lo, hi), p| {
            (x.max(p.batch), lo.min(p.ms_scene), hi.max(p.ms_scene))
        });
    let root = SVGBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("CPU ms/scene against batch ({machine})"),
            ("sans-serif", 16),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(
            (1f64..(xmax as f64) * 1.2).log_scale(),
            (ymin * 0.7..ymax * 1.4).log_scale(),
        )?;
    chart
        .configure_mesh()
        .x_desc("batch (scenes per call, log)")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_desc("ms per scene (log)")
        .draw()?;
    let colours = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];
    for (mi, (m, n)) in models(pts).iter().enumerate() {
        for (ki, k) in ks(pts).into_iter().enumerate() {
            let mut line: Vec<(f64, f64)> = on
                .iter()
                .filter(|p| p.model == *m && p.k == k)
                .map(|p| (p.batch as f64, p.ms_scene))
                .collect();
            line.sort_by(|a, b| a.0.total_cmp(&b.0));
            let colour = colours[ki % colours.len()];
            let style = if mi == 0 {
                colour.stroke_width(2)
            } else {
                colour.mix(0.6).stroke_width(1)
            };
            chart
                .draw_series(LineSeries::new(line.clone(), style))?
                .label(format!("{m} (N = {n}), K = {k}"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
            chart.draw_series(
                line.iter()
                    .map(|&(x, y)| Circle::new((x, y), 3, colour.filled())),
            )?;
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::MiddleRight)
        .draw()?;
    root.present()?;
    Ok(())
}
