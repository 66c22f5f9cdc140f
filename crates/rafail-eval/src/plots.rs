//! The report's plots, each drawn twice from one description (SVG for the report, PNG for
//! viewers without SVG): detection delay distributions, per-relationship score traces with
//! their thresholds, and the alpha sweep of the detector's rule. Text is laid out with the
//! embedded Noto Sans (no system fonts needed).

use std::error::Error;
use std::path::{Path, PathBuf};

use plotters::coord::Shift;
use plotters::coord::combinators::BindKeyPoints;
use plotters::prelude::*;

use crate::evaluate::{EpisodeTrace, EpisodeTruth, SweepPoint};
use crate::method::Verdict;

type PlotResult = Result<(), Box<dyn Error>>;

/// A figure that can be drawn on any plotters backend.
trait Figure {
    /// Pixel size of the figure.
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> PlotResult
    where
        DB::ErrorType: 'static;
}

/// Draws `figure` into `<stem>.svg` and `<stem>.png`; returns both paths.
fn render<F: Figure>(stem: &Path, figure: &F) -> Result<[PathBuf; 2], Box<dyn Error>> {
    rafail_train::report::register_plot_fonts()?;
    let svg = stem.with_extension("svg");
    let png = stem.with_extension("png");
    let at = |path: &Path| {
        let shown = path.display().to_string();
        move |e: Box<dyn Error>| -> Box<dyn Error> { format!("{shown}: {e}").into() }
    };
    let size = figure.size();
    figure
        .draw(&SVGBackend::new(&svg, size).into_drawing_area())
        .map_err(at(&svg))?;
    let (width, height) = size;
    let mut rgb = vec![0_u8; width as usize * height as usize * 3];
    figure
        .draw(&BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area())
        .map_err(at(&png))?;
    write_png(&png, size, &rgb).map_err(at(&png))?;
    Ok([svg, png])
}

/// Encodes an 8-bit RGB buffer as PNG.
fn write_png(path: &Path, (width, height): (u32, u32), rgb: &[u8]) -> PlotResult {
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut encoder = png::Encoder::new(file, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(rgb)?;
    writer.finish()?;
    Ok(())
}

const PALETTE: [RGBColor; 6] = [BLUE, RED, GREEN, MAGENTA, CYAN, BLACK];

/// A value range that contains `values` (and `always`), padded, never empty.
fn span(values: impl Iterator<Item = f64>, always: &[f64]) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values
        .chain(always.iter().copied())
        .filter(|v| v.is_finite())
    {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !(lo.is_finite() && hi.is_finite()) {
        return (0.0, 1.0);
    }
    let pad = ((hi - lo) * 0.08).max(1e-6);
    (lo - pad, hi + pad)
}

/// Linear-interpolated quantile of sorted values.
fn quantile(sorted: &[f64], q: f64) -> f64 {
    let at = q * (sorted.len() - 1) as f64;
    let (i, frac) = (at.floor() as usize, at - at.floor());
    let next = sorted[(i + 1).min(sorted.len() - 1)];
    sorted[i] + frac * (next - sorted[i])
}

/// Horizontal box plots, one row per method with its name on the y axis (quartiles, whiskers
/// at the extremes) and every delay drawn as a point on its row; the figure grows with the
/// number of methods so every name stays readable. Writes `<stem>.svg` and `<stem>.png`.
pub fn delays(
    stem: &Path,
    task: &str,
    methods: &[(String, Vec<f64>)],
) -> Result<[PathBuf; 2], Box<dyn Error>> {
    render(stem, &Delays { task, methods })
}

struct Delays<'a> {
    task: &'a str,
    methods: &'a [(String, Vec<f64>)],
}

/// Pixels per method row of the delay plot.
const DELAY_ROW: u32 = 30;
/// Font size of the delay plot's method names.
const DELAY_LABEL_FONT: u32 = 14;

impl Delays<'_> {
    fn names(&self) -> Vec<String> {
        self.methods
            .iter()
            .map(|(n, d)| format!("{n} (n={})", d.len()))
            .collect()
    }

    /// Width of the name column: about 0.45 em per character of the longest name (Noto Sans
    /// averages about 0.4 em at the SVG backend's scale).
    fn label_width(&self) -> u32 {
        let chars = self.names().iter().map(|n| n.chars().count()).max();
        let chars = u32::try_from(chars.unwrap_or(0)).unwrap_or(u32::MAX / 16);
        (chars * DELAY_LABEL_FONT * 9 / 20 + 16).clamp(80, 480)
    }
}

impl Figure for Delays<'_> {
    fn size(&self) -> (u32, u32) {
        let rows = u32::try_from(self.methods.len().max(1))
            .unwrap_or(200)
            .min(200);
        (560 + self.label_width(), 120 + DELAY_ROW * rows)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let Delays { task, methods } = *self;
        root.fill(&WHITE)?;
        let names = self.names();
        let (lo, hi) = span(methods.iter().flat_map(|(_, d)| d.iter().copied()), &[0.0]);
        // Integer y in tenths of a row: method i is centred at 10 (rows - 1 - i), so the first
        // method is the top row (plotters formats custom key points only on an integer axis).
        let rows = i32::try_from(methods.len().max(1)).unwrap_or(i32::MAX / 10);
        let centre = |i: usize| 10 * (rows - 1 - i32::try_from(i).unwrap_or(0));
        let centres: Vec<i32> = (0..methods.len()).map(centre).collect();
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!("{task}: detection delay of true positives"),
                ("sans-serif", 18),
            )
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(self.label_width())
            .build_cartesian_2d(lo..hi, (-5..10 * rows - 5).with_key_points(centres))?;
        let label = |y: &i32| {
            usize::try_from(rows - 1 - y / 10)
                .ok()
                .filter(|_| y % 10 == 0)
                .and_then(|i| names.get(i).cloned())
                .unwrap_or_default()
        };
        chart
            .configure_mesh()
            .disable_y_mesh()
            .max_light_lines(1)
            .y_label_formatter(&label)
            .x_label_formatter(&|v: &f64| format!("{:.2}", if v.abs() < 1e-9 { 0.0 } else { *v }))
            .y_label_style(("sans-serif", DELAY_LABEL_FONT))
            .x_desc("(alarm - failure step) / longest successful execution")
            .draw()?;
        chart.draw_series(DashedLineSeries::new(
            vec![(0.0, -5), (0.0, 10 * rows - 5)],
            6,
            4,
            BLACK.mix(0.5).stroke_width(1),
        ))?;
        for (i, (_, values)) in methods.iter().enumerate() {
            let colour = PALETTE[i % PALETTE.len()];
            let y = centre(i);
            let mut sorted: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
            if sorted.is_empty() {
                continue;
            }
            sorted.sort_by(f64::total_cmp);
            let (q1, q2, q3) = (
                quantile(&sorted, 0.25),
                quantile(&sorted, 0.5),
                quantile(&sorted, 0.75),
            );
            let (min, max) = (sorted[0], sorted[sorted.len() - 1]);
            chart.draw_series([
                Rectangle::new([(q1, y - 3), (q3, y + 1)], colour.mix(0.15).filled()),
                Rectangle::new([(q1, y - 3), (q3, y + 1)], colour.stroke_width(1)),
            ])?;
            chart.draw_series([
                PathElement::new(vec![(q2, y - 3), (q2, y + 1)], colour.stroke_width(2)),
                PathElement::new(vec![(q3, y - 1), (max, y - 1)], colour.stroke_width(1)),
                PathElement::new(vec![(q1, y - 1), (min, y - 1)], colour.stroke_width(1)),
                PathElement::new(vec![(max, y - 2), (max, y)], colour.stroke_width(1)),
                PathElement::new(vec![(min, y - 2), (min, y)], colour.stroke_width(1)),
            ])?;
            // The delays as points just above the box, with a deterministic jitter so
            // coincident delays stay visible.
            chart.draw_series(
                values
                    .iter()
                    .enumerate()
                    .filter(|(_, v)| v.is_finite())
                    .map(|(j, &v)| {
                        let jitter = [0, 1, 0, 1][j % 4];
                        Circle::new((v, y + 2 + jitter), 3, colour.mix(0.7).filled())
                    }),
            )?;
        }
        root.present()?;
        Ok(())
    }
}

/// Per relationship, the score over the rollout (observed steps only) and the detector's threshold for it
/// (dashed); vertical lines at the annotated failure step and the detector's alarm; writes
/// `<stem>.svg` and `<stem>.png`.
pub fn trace(
    stem: &Path,
    task: &str,
    relationships: &[String],
    trace: &EpisodeTrace,
    truth: &EpisodeTruth,
    verdict: &Verdict,
) -> Result<[PathBuf; 2], Box<dyn Error>> {
    render(
        stem,
        &Trace {
            task,
            relationships,
            trace,
            truth,
            verdict,
        },
    )
}

struct Trace<'a> {
    task: &'a str,
    relationships: &'a [String],
    trace: &'a EpisodeTrace,
    truth: &'a EpisodeTruth,
    verdict: &'a Verdict,
}

impl Figure for Trace<'_> {
    fn size(&self) -> (u32, u32) {
        (820, 440)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let Trace {
            task,
            relationships,
            trace,
            truth,
            verdict,
        } = *self;
        root.fill(&WHITE)?;
        let len = trace.steps.len().max(2);
        let (_, hi) = span(
            trace
                .steps
                .iter()
                .flatten()
                .filter(|p| p.observed)
                .map(|p| f64::from(p.score))
                .chain(trace.steps.iter().flatten().map(|p| f64::from(p.threshold))),
            &[0.0],
        );
        let outcome = if truth.success {
            "successful"
        } else {
            "failed"
        };
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!("{task}: rollout {} ({outcome})", truth.episode),
                ("sans-serif", 18),
            )
            .margin(14)
            .x_label_area_size(36)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..(len - 1) as f64, 0.0..hi)?;
        chart
            .configure_mesh()
            .x_desc("step (10 Hz)")
            .y_desc("RND score")
            .draw()?;
        for (k, name) in relationships.iter().enumerate() {
            let colour = PALETTE[k % PALETTE.len()];
            // Unobserved steps break the line: the relationship had no score there.
            let mut segments: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
            for (t, step) in trace.steps.iter().enumerate() {
                match step.get(k) {
                    Some(p) if p.observed => {
                        if let Some(last) = segments.last_mut() {
                            last.push((t as f64, f64::from(p.score)));
                        }
                    }
                    _ => {
                        if segments.last().is_some_and(|s| !s.is_empty()) {
                            segments.push(Vec::new());
                        }
                    }
                }
            }
            let threshold: Vec<(f64, f64)> = trace
                .steps
                .iter()
                .enumerate()
                .filter_map(|(t, step)| step.get(k).map(|p| (t as f64, f64::from(p.threshold))))
                .collect();
            chart
                .draw_series(DashedLineSeries::new(
                    threshold,
                    8,
                    5,
                    colour.mix(0.8).stroke_width(1),
                ))?
                .label(format!("{name} (dashed: threshold)"))
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour));
            for segment in segments.into_iter().filter(|s| !s.is_empty()) {
                chart.draw_series(LineSeries::new(segment, colour.stroke_width(2)))?;
            }
        }
        if let Some(step) = truth.failure_step {
            let x = step as f64;
            chart
                .draw_series([PathElement::new(
                    vec![(x, 0.0), (x, hi)],
                    BLACK.stroke_width(2),
                )])?
                .label("annotated failure step")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK));
        }
        if let Some(step) = verdict.first_alarm_step {
            let x = step as f64;
            let style = RGBColor(255, 140, 0);
            chart
                .draw_series([PathElement::new(
                    vec![(x, 0.0), (x, hi)],
                    style.stroke_width(2),
                )])?
                .label("detector alarm")
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], style));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    }
}

/// TPR and FPR of the detector's rule against the calibration alpha, with the line `FPR =
/// alpha` for reference, labelled `bound` (what alpha bounds under the calibration rule: each
/// relationship's false alarms, so the episode FPR may exceed it up to R alpha; or the
/// detector's, on demonstrations).
/// Writes `<stem>.svg` and `<stem>.png`.
pub fn alpha_sweep(
    stem: &Path,
    task: &str,
    sweep: &[SweepPoint],
    bound: &str,
) -> Result<[PathBuf; 2], Box<dyn Error>> {
    render(stem, &Sweep { task, sweep, bound })
}

struct Sweep<'a> {
    task: &'a str,
    sweep: &'a [SweepPoint],
    /// Legend of the `FPR = alpha` line: what alpha bounds.
    bound: &'a str,
}

impl Figure for Sweep<'_> {
    fn size(&self) -> (u32, u32) {
        (720, 420)
    }
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> PlotResult
    where
        DB::ErrorType: 'static,
    {
        let Sweep { task, sweep, bound } = *self;
        root.fill(&WHITE)?;
        let top = sweep.iter().map(|p| f64::from(p.alpha)).fold(0.5, f64::max) + 0.05;
        let mut chart = ChartBuilder::on(root)
            .caption(
                format!("{task}: detector rule against calibration alpha"),
                ("sans-serif", 18),
            )
            .margin(14)
            .x_label_area_size(36)
            .y_label_area_size(54)
            .build_cartesian_2d(0.0..top, 0.0..1.02)?;
        chart
            .configure_mesh()
            .x_desc("alpha (target miscoverage)")
            .y_desc("rate on the rollouts")
            .draw()?;
        let series = |f: fn(&SweepPoint) -> f64| -> Vec<(f64, f64)> {
            sweep
                .iter()
                .map(|p| (f64::from(p.alpha), f(p)))
                .filter(|(_, v)| v.is_finite())
                .collect()
        };
        for (name, colour, values) in [
            ("TPR", BLUE, series(|p| p.tpr)),
            ("FPR", RED, series(|p| p.fpr)),
        ] {
            chart
                .draw_series(LineSeries::new(values.clone(), colour.stroke_width(2)))?
                .label(name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour));
            chart.draw_series(
                values
                    .into_iter()
                    .map(|xy| Circle::new(xy, 3, colour.filled())),
            )?;
        }
        chart
            .draw_series(DashedLineSeries::new(
                vec![(0.0, 0.0), (top, top)],
                6,
                4,
                BLACK.mix(0.5).stroke_width(1),
            ))?
            .label(bound)
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.mix(0.5)));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pouring's 17+ rows with the longest names the report has: the figure grows a row per
    /// method and a name column as wide as the longest name, so no two names share a line.
    /// The PNG is left in the temp dir for looking at (`rafail-eval-delay-plot/`).
    #[test]
    fn delay_plot_gives_every_method_its_own_row() {
        let names = [
            "RAFAIL (gate)",
            "RAFAIL (gate, relationship calibration)",
            "RAFAIL (gate, untrained encoder)",
            "RAFAIL (gate, persistence 3)",
            "RAFAIL (weight)",
            "RAFAIL (theta_imp = 0)",
            "Scene (whole scene)",
            "Scene (entities only)",
            "RND (mean)",
            "RND (max)",
            "PCA-kmeans (mean)",
            "PCA-kmeans (max)",
            "logpZO (mean)",
            "logpZO (max)",
            "logpO (max)",
            "logpZO (mean) + CP band",
            "ACE",
            "FIPER",
        ];
        let methods: Vec<(String, Vec<f64>)> = names
            .iter()
            .enumerate()
            .map(|(i, n)| {
                let delays = (0..i % 7)
                    .map(|j| -0.3 + 0.05 * i as f64 + 0.04 * j as f64)
                    .collect();
                (n.to_string(), delays)
            })
            .collect();
        let dir = std::env::temp_dir().join("rafail-eval-delay-plot");
        std::fs::create_dir_all(&dir).unwrap();
        let [svg, png] = delays(&dir.join("delay_pouring"), "pouring", &methods).unwrap();
        let figure = Delays {
            task: "pouring",
            methods: &methods,
        };
        let (width, height) = figure.size();
        assert!(height >= DELAY_ROW * names.len() as u32, "{height}");
        // The longest name (44 characters with its count) fits its column.
        assert!(
            figure.label_width() >= 44 * DELAY_LABEL_FONT * 2 / 5,
            "{width}"
        );
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[12..16], b"IHDR");
        assert_eq!(
            u32::from_be_bytes(bytes[20..24].try_into().unwrap()),
            height
        );
        // Every name is its own text element in the SVG, not one joined line.
        let text = std::fs::read_to_string(&svg).unwrap();
        for name in names {
            assert!(text.contains(&format!("\n{name} (n=")), "{name}");
        }
        println!("{}", png.display());
    }
}
