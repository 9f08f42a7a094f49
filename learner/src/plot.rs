//! The learning curve: evaluation return (± one std) over env steps, as a PNG.
//!
//! Text needs a TrueType font: `$DELAYRL_FONT`, else DejaVu Sans from a release
//! bundle's `share/fonts/` beside its `bin/`, else Debian's (`fonts-dejavu-core`,
//! which `deploy/bootstrap.sh` installs).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;

const FONT_CANDIDATES: [&str; 2] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers the font once; `Err` says why there is none.
fn font() -> Result<(), String> {
    static FONT: OnceLock<Result<(), String>> = OnceLock::new();
    FONT.get_or_init(|| {
        let path = std::env::var_os("DELAYRL_FONT")
            .map(PathBuf::from)
            .or_else(|| {
                delayrl_common::process::bundled("fonts/DejaVuSans.ttf").filter(|p| p.is_file())
            })
            .or_else(|| {
                FONT_CANDIDATES
                    .iter()
                    .map(PathBuf::from)
                    .find(|p| p.is_file())
            })
            .ok_or("no TrueType font (set DELAYRL_FONT or install fonts-dejavu-core)")?;
        let bytes = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| format!("{} is not a usable font", path.display()))
    })
    .clone()
}

/// One evaluation: `(env step, mean return, std of the return)`.
pub type CurvePoint = (f64, f64, f64);

/// A labelled learning curve.
pub type Series = (String, Vec<CurvePoint>);

/// `(step, mean, std)` rows of a `metrics.csv`.
pub fn read_curve(metrics: &Path) -> Result<Vec<CurvePoint>, String> {
    read_columns(metrics, "eval_return", Some("eval_return_std"))
}

/// `(step, mean, std)` rows of a `metrics.csv` from the columns `mean` and `std`
/// (none: 0).
fn read_columns(metrics: &Path, mean: &str, std: Option<&str>) -> Result<Vec<CurvePoint>, String> {
    let text =
        std::fs::read_to_string(metrics).map_err(|e| format!("{}: {e}", metrics.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .ok_or("empty metrics file")?
        .split(',')
        .collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .ok_or(format!("metrics file has no column {name}"))
    };
    let (s, m) = (col("step")?, col(mean)?);
    let d = std.map(col).transpose()?;
    lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            let num = |i: usize| {
                f.get(i)
                    .and_then(|v| v.parse::<f64>().ok())
                    .ok_or(format!("bad row: {l}"))
            };
            Ok((num(s)?, num(m)?, d.map_or(Ok(0.0), num)?))
        })
        .collect()
}

/// A run's title: env, delay, method and algorithm, e.g.
/// `HalfCheetah-v4 · fixed delay 4 · augmented-mlp SAC`.
pub fn run_title(cfg: &crate::config::TrainConfig) -> String {
    let d = &cfg.env.delay;
    let delay = if d.max == 0 {
        "no delay".to_owned()
    } else {
        format!("{} delay {}", d.kind, d.max)
    };
    format!(
        "{} · {delay} · {} {}",
        cfg.env.id,
        cfg.agent.method,
        cfg.agent.algo.to_string().to_uppercase()
    )
}

/// Draws the learning curve of `metrics` into `png`: the evaluation return with its
/// ± one std band (over the evaluation's episodes).
///
/// A run without evaluations (an external env's: its eval columns are NaN) shows the
/// mean return of the training episodes instead.
pub fn learning_curve(metrics: &Path, png: &Path, title: &str) -> Result<(), String> {
    let rows = read_curve(metrics)?;
    if rows.iter().any(|r| r.1.is_finite()) || rows.is_empty() {
        return learning_curves(&[("evaluation return ± std".to_owned(), rows)], png, title);
    }
    let train = read_columns(metrics, "train_return", None)?;
    learning_curves(
        &[("training return (last 10 episodes)".to_owned(), train)],
        png,
        title,
    )
}

/// Draws several labelled curves `(step, mean, std)` into one PNG (a legend when
/// labels are given).
pub fn learning_curves(series: &[Series], png: &Path, title: &str) -> Result<(), String> {
    curves(series, png, title, ("env steps", "return"), None)
}

/// Draws labelled curves `(x, mean, band)` into one PNG with these axis labels
/// `(x, y)`; the band is ± the third value (a std or an S.E.M.). A band that is not a
/// number (NaN: unknown, e.g. the S.E.M. of one seed) is no band, and its point is
/// drawn hollow, unlike a known band of 0 (filled). `mark`: an x drawn as a dashed
/// vertical line (where a shorter grid stopped).
pub fn curves(
    series: &[Series],
    png: &Path,
    title: &str,
    (x_desc, y_desc): (&str, &str),
    mark: Option<f64>,
) -> Result<(), String> {
    font()?;
    let root = BitMapBackend::new(png, (800, 500)).into_drawing_area();
    draw_curves(&root, series, title, (x_desc, y_desc), mark)
        .map_err(|e| format!("drawing {}: {e}", png.display()))
}

/// [`curves`] onto any drawing area.
fn draw_curves<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    series: &[Series],
    title: &str,
    (x_desc, y_desc): (&str, &str),
    mark: Option<f64>,
) -> Result<(), String> {
    // Points whose step or mean is not a number (NaN: no evaluation) are not drawn.
    let drawable = |r: &CurvePoint| r.0.is_finite() && r.1.is_finite();
    // The half-width of a point's band: none where it is unknown.
    let half = |r: &CurvePoint| if r.2.is_finite() { r.2 } else { 0.0 };
    let all = || {
        series
            .iter()
            .flat_map(|(_, rows)| rows.iter())
            .filter(|r| drawable(r))
    };
    if all().next().is_none() {
        return Ok(());
    }
    let x_max = all().map(|r| r.0).fold(1.0, f64::max);
    // A short axis (delay steps) is labelled at every whole number, a long one (env
    // steps) at ten places.
    let x_labels = if x_max <= 20.0 {
        x_max as usize + 1
    } else {
        10
    };
    let lo = all().map(|r| r.1 - half(r)).fold(f64::INFINITY, f64::min);
    let hi = all()
        .map(|r| r.1 + half(r))
        .fold(f64::NEG_INFINITY, f64::max);
    let pad = ((hi - lo) * 0.05).max(1.0);
    root.fill(&WHITE).map_err(|e| e.to_string())?;
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 24))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..x_max * 1.02, (lo - pad)..(hi + pad))
        .map_err(|e| e.to_string())?;
    chart
        .configure_mesh()
        .x_labels(x_labels)
        // Whole env steps, not 2000.0.
        .x_label_formatter(&|x| format!("{}", x.round() as i64))
        .x_desc(x_desc)
        .y_desc(y_desc)
        .draw()
        .map_err(|e| e.to_string())?;
    if let Some(x) = mark.filter(|x| x.is_finite()) {
        // Dashes of a fiftieth of the y range, as short segments.
        let (y0, y1) = (lo - pad, hi + pad);
        let dash = (y1 - y0) / 50.0;
        let grey = RGBColor(110, 110, 110);
        chart
            .draw_series((0..25).map(|i| {
                let a = y0 + 2.0 * i as f64 * dash;
                PathElement::new(vec![(x, a), (x, (a + dash).min(y1))], grey.stroke_width(2))
            }))
            .map_err(|e| e.to_string())?;
    }
    for (i, (label, rows)) in series.iter().enumerate() {
        let rows: Vec<CurvePoint> = rows.iter().copied().filter(drawable).collect();
        let color = Palette99::pick(i).to_rgba();
        let band: Vec<(f64, f64)> = rows
            .iter()
            .map(|r| (r.0, r.1 + half(r)))
            .chain(rows.iter().rev().map(|r| (r.0, r.1 - half(r))))
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(band, color.mix(0.15))))
            .map_err(|e| e.to_string())?;
        // Every point marked, with its ± as a bar: a series of one point shows too.
        chart
            .draw_series(
                rows.iter()
                    .filter(|r| half(r) > 0.0)
                    .map(|r| PathElement::new(vec![(r.0, r.1 - r.2), (r.0, r.1 + r.2)], color)),
            )
            .map_err(|e| e.to_string())?;
        let line = chart
            .draw_series(LineSeries::new(
                rows.iter().map(|r| (r.0, r.1)),
                color.stroke_width(2),
            ))
            .map_err(|e| e.to_string())?;
        if !label.is_empty() {
            line.label(label.as_str()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        }
        chart
            .draw_series(rows.iter().map(|r| {
                let style = if r.2.is_finite() {
                    color.filled()
                } else {
                    WHITE.filled()
                };
                Circle::new((r.0, r.1), if r.2.is_finite() { 3 } else { 4 }, style)
            }))
            .map_err(|e| e.to_string())?;
        // The ring of a hollow point (its band unknown).
        chart
            .draw_series(
                rows.iter()
                    .filter(|r| !r.2.is_finite())
                    .map(|r| Circle::new((r.0, r.1), 4, color.stroke_width(2))),
            )
            .map_err(|e| e.to_string())?;
    }
    if series.iter().any(|(l, _)| !l.is_empty()) {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperLeft)
            .draw()
            .map_err(|e| e.to_string())?;
    }
    root.present().map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_title_names_env_delay_method_and_algorithm() {
        let cfg = crate::config::TrainConfig::from_toml(
            "[env]\nid = \"HalfCheetah-v4\"\ndelay = { kind = \"unfixed\", max = 4 }\n[agent]\nmethod = \"augmented-mlp\"\nalgo = \"td3\"\n",
        )
        .expect("config");
        assert_eq!(
            run_title(&cfg),
            "HalfCheetah-v4 · unfixed delay 4 · augmented-mlp TD3"
        );
        let cfg =
            crate::config::TrainConfig::from_toml("[env]\nid = \"Hopper-v4\"\n").expect("config");
        assert!(run_title(&cfg).starts_with("Hopper-v4 · no delay · "));
    }

    #[test]
    fn a_curve_is_drawn_from_a_metrics_file() {
        let dir = std::env::temp_dir().join(format!("delayrl-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let csv = dir.join("metrics.csv");
        std::fs::write(
            &csv,
            "step,eval_return,eval_return_std\n1000,10.5,2.0\n2000,55.0,12.5\n3000,140.0,8.0\n",
        )
        .expect("csv");
        assert_eq!(
            read_curve(&csv).expect("rows"),
            vec![
                (1000.0, 10.5, 2.0),
                (2000.0, 55.0, 12.5),
                (3000.0, 140.0, 8.0)
            ]
        );
        let png = dir.join("curve.png");
        learning_curve(&csv, &png, "a title").expect("drawn");
        let bytes = std::fs::read(&png).expect("png");
        assert!(bytes.starts_with(b"\x89PNG"), "a PNG");
        std::fs::write(&csv, "step,eval_return\n1,2\n").expect("csv");
        let e = learning_curve(&csv, &png, "t").expect_err("no std column");
        assert!(e.contains("eval_return_std"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_run_without_evaluations_draws_its_training_return() {
        let dir = std::env::temp_dir().join(format!("delayrl-plot-nan-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let csv = dir.join("metrics.csv");
        std::fs::write(
            &csv,
            "step,eval_return,eval_return_std,train_return\n1000,NaN,NaN,-1200.5\n2000,NaN,NaN,-400.0\n",
        )
        .expect("csv");
        assert!(read_curve(&csv).expect("rows").iter().all(|r| r.1.is_nan()));
        assert_eq!(
            read_columns(&csv, "train_return", None).expect("rows"),
            vec![(1000.0, -1200.5, 0.0), (2000.0, -400.0, 0.0)]
        );
        let png = dir.join("curve.png");
        learning_curve(&csv, &png, "external").expect("drawn");
        assert!(std::fs::read(&png).expect("png").starts_with(b"\x89PNG"));
        // Points that are no numbers are left out, not drawn to infinity.
        let series = [(
            "x".to_owned(),
            vec![(1.0, f64::NAN, f64::NAN), (2.0, 3.0, 1.0)],
        )];
        learning_curves(&series, &png, "t").expect("drawn");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// `series` drawn into an RGB buffer.
    fn pixels(series: &[Series]) -> Vec<u8> {
        pixels_marked(series, None)
    }

    fn pixels_marked(series: &[Series], mark: Option<f64>) -> Vec<u8> {
        font().expect("a font");
        let (w, h) = (400, 300);
        let mut buf = vec![0u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
            draw_curves(&root, series, "t", ("x", "y"), mark).expect("drawn");
        }
        buf
    }

    #[test]
    fn a_marked_step_is_a_dashed_vertical_line() {
        let series = [("m".to_owned(), vec![(0.0, 10.0, 1.0), (100.0, 20.0, 1.0)])];
        let plain = pixels_marked(&series, None);
        let marked = pixels_marked(&series, Some(50.0));
        // What the mark adds: pixels in one narrow band of columns, and enough of them
        // for a line across the plot.
        let changed: Vec<usize> = plain
            .chunks(3)
            .zip(marked.chunks(3))
            .enumerate()
            .filter(|(_, (a, b))| a != b)
            .map(|(i, _)| i)
            .collect();
        let cols: std::collections::BTreeSet<usize> = changed.iter().map(|i| i % 400).collect();
        let rows: std::collections::BTreeSet<usize> = changed.iter().map(|i| i / 400).collect();
        assert!(
            changed.len() > 50,
            "the mark is drawn: {} pixels",
            changed.len()
        );
        assert!(cols.len() <= 4, "one vertical line, not columns {cols:?}");
        // Dashed: it covers a good part of the plot's height, with gaps.
        let (top, bottom) = (rows.first().copied(), rows.last().copied());
        let span = bottom.zip(top).map_or(0, |(b, t)| b - t + 1);
        assert!(
            span > 150 && rows.len() < span,
            "{} rows over {span}",
            rows.len()
        );
        // A mark that is not a number is not drawn (and nothing fails).
        assert!(pixels_marked(&series, Some(f64::NAN)) == plain);
    }

    #[test]
    fn a_point_whose_band_is_unknown_is_drawn_hollow_not_dropped() {
        let with = |band: f64| [("m".to_owned(), vec![(0.0, 10.0, band), (4.0, 20.0, band)])];
        let color = Palette99::pick(0).to_rgba();
        let has_color = |buf: &[u8]| {
            buf.chunks(3)
                .any(|p| p == [color.0, color.1, color.2].as_slice())
        };
        let unknown = pixels(&with(f64::NAN));
        assert!(has_color(&unknown), "the series is drawn");
        let zero = pixels(&with(0.0));
        assert!(has_color(&zero));
        // Hollow rings (unknown) and filled dots (a band of 0) differ.
        assert_ne!(unknown, zero);
        // A known band widens the axis and draws bars; an unknown one is no band.
        assert_ne!(pixels(&with(5.0)), zero);
    }
}
