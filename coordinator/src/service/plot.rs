//! A PNG of the fitness curves, for a quick look at a run: the best, mean and median fitness of
//! each generation against the generation, with labelled axes, ticks, a title and a legend.
//! The y axis is log10 when minimising all-positive values (e.g. textbook functions), and its
//! label says so. Text is drawn with DejaVu Sans, compiled into the binary
//! (`coordinator/assets/`, licence beside it), so no font is needed on the machine.

use anyhow::{Result, anyhow};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};
use std::path::Path;
use std::sync::OnceLock;

/// DejaVu Sans 2.37 (Debian's fonts-dejavu-core); licence in `assets/DejaVuSans-LICENSE.txt`.
static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// Width and height of the picture in pixels.
pub const SIZE: (u32, u32) = (900, 560);

/// One completed generation on the plot. `mean` and `median` are NaN where they are not known
/// (generations before a resume without a history file): those points are left out.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    pub generation: u64,
    pub best: f64,
    pub mean: f64,
    pub median: f64,
}

/// What is drawn: the run's points, its name and its direction.
pub struct Chart<'a> {
    /// The run id; the title says "fitness per generation" alone when it is empty.
    pub run_id: &'a str,
    pub maximize: bool,
    pub points: &'a [Point],
}

/// Registers the shipped font as plotters' "sans-serif" (the family every default style uses).
fn font() -> Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok =
        *REGISTERED.get_or_init(|| register_font("sans-serif", FontStyle::Normal, FONT).is_ok());
    ok.then_some(())
        .ok_or_else(|| anyhow!("the shipped font DejaVuSans.ttf does not parse"))
}

/// Draws `chart` to `path` (PNG), atomically: a temporary file in the same folder, then a rename.
pub fn draw(path: &Path, chart: &Chart) -> Result<()> {
    if chart.points.is_empty() {
        return Ok(());
    }
    // The encoder picks the format from the extension, so the temporary name ends in .png too.
    let name = path
        .file_name()
        .map_or("plot".into(), |n| n.to_string_lossy().into_owned());
    let tmp = path.with_file_name(format!(".{name}.tmp.png"));
    let drawn = paint(BitMapBackend::new(&tmp, SIZE).into_drawing_area(), chart)
        .map_err(|e| anyhow!("drawing {}: {e}", path.display()));
    if let Err(e) = drawn {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// The y axis: what it shows, its range, and how a fitness value maps onto it.
struct Axis {
    log: bool,
    label: String,
    /// The range of the plotted (possibly log10) values, padded.
    lo: f64,
    hi: f64,
}

impl Axis {
    fn of(chart: &Chart) -> Axis {
        let values = || {
            chart
                .points
                .iter()
                .flat_map(|p| [p.best, p.mean, p.median])
                .filter(|v| v.is_finite())
        };
        let log = !chart.maximize && values().all(|v| v > 0.0);
        let label = match (chart.maximize, log) {
            (true, _) => "fitness (higher is better)",
            (false, true) => "fitness, log10 scale (lower is better)",
            (false, false) => "fitness (lower is better)",
        };
        let (lo, hi) = values()
            .map(|v| if log { v.log10() } else { v })
            .fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(v), hi.max(v)));
        let (lo, hi) = if lo > hi { (0.0, 1.0) } else { (lo, hi) };
        let pad = ((hi - lo) * 0.05).max(1e-9 * (1.0 + hi.abs()));
        Axis {
            log,
            label: label.into(),
            lo: lo - pad,
            hi: hi + pad,
        }
    }

    /// How many tick labels at most: on a log axis spanning 2 decades or more, few enough that
    /// they fall on whole powers of ten.
    fn labels(&self) -> usize {
        let span = self.hi - self.lo;
        if self.log && span >= 2.0 {
            (span.floor() as usize + 1).clamp(3, 10)
        } else {
            8
        }
    }

    fn y(&self, v: f64) -> f64 {
        if self.log { v.log10() } else { v }
    }

    /// A tick's label, in fitness units (10^y on the log axis).
    fn tick(&self, y: f64) -> String {
        if self.log {
            return number(10f64.powf(y));
        }
        let span = self.hi - self.lo;
        let size = self.lo.abs().max(self.hi.abs());
        if y.abs() < span * 1e-6 {
            "0".into()
        } else if (1e-3..1e6).contains(&size) {
            // Enough decimals to tell ticks about span / 10 apart.
            let decimals = (2 - span.log10().floor() as i32).clamp(0, 8) as usize;
            trim(format!("{y:.decimals$}"))
        } else {
            number(y)
        }
    }
}

/// Drops a fixed-point number's trailing zeros (and a bare point).
fn trim(s: String) -> String {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

/// A number alone: 3 significant digits (all the units' digits from 1000 on), scientific
/// notation outside [1e-3, 1e5).
fn number(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 {
        "0".into()
    } else if (1e-3..1e5).contains(&a) {
        let decimals = (2 - a.log10().floor() as i32).clamp(0, 6) as usize;
        trim(format!("{v:.decimals$}"))
    } else {
        let s = format!("{v:.2e}");
        match s.split_once('e') {
            Some((m, e)) => format!("{}e{e}", trim(m.to_string())),
            None => s,
        }
    }
}

/// Draws the chart on `root` (any backend: a file, or a buffer in the tests).
fn paint<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, chart: &Chart) -> Result<(), String>
where
    DB::ErrorType: 'static,
{
    font().map_err(|e| e.to_string())?;
    let err = |e: DrawingAreaErrorKind<DB::ErrorType>| format!("{e:?}");
    let axis = Axis::of(chart);
    let points = chart.points;
    let first = points.first().map_or(0, |p| p.generation);
    let last = points.last().map_or(1, |p| p.generation).max(first + 1);
    // Even font sizes only: plotters' ab_glyph text truncates half a size when it places each
    // glyph, which at odd sizes sets some glyphs (the decimal point) a pixel off the baseline.
    let title = if chart.run_id.is_empty() {
        "fitness per generation".to_string()
    } else {
        format!("{}: fitness per generation", chart.run_id)
    };

    root.fill(&WHITE).map_err(err)?;
    let mut cc = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(46)
        .y_label_area_size(80)
        .build_cartesian_2d(first..last, axis.lo..axis.hi)
        .map_err(err)?;
    cc.configure_mesh()
        .x_desc("generation")
        .y_desc(axis.label.as_str())
        .axis_desc_style(("sans-serif", 16))
        .label_style(("sans-serif", 14))
        .x_labels(10)
        .y_labels(axis.labels())
        .y_label_formatter(&|y| axis.tick(*y))
        .light_line_style(WHITE)
        .bold_line_style(RGBColor(225, 225, 225))
        .draw()
        .map_err(err)?;

    let dots = if points.len() <= 40 { 3 } else { 0 };
    // Name, colour, line width and value of each series.
    type Series = (&'static str, RGBColor, u32, fn(&Point) -> f64);
    let series: [Series; 3] = [
        ("best", RGBColor(31, 119, 180), 2, |p| p.best),
        ("median", RGBColor(44, 160, 44), 2, |p| p.median),
        ("mean", RGBColor(255, 127, 14), 1, |p| p.mean),
    ];
    let lines: Vec<_> = series
        .into_iter()
        .map(|(name, colour, width, value)| {
            let line: Vec<(u64, f64)> = points
                .iter()
                .filter(|p| value(p).is_finite())
                .map(|p| (p.generation, axis.y(value(p))))
                .collect();
            (name, colour, width, line)
        })
        .filter(|(.., line)| !line.is_empty())
        .collect();
    // The legend lists best first; the lines are drawn the other way round, so that the best
    // lies on top of the median and the median on top of the mean.
    for (name, colour, ..) in &lines {
        let colour = *colour;
        cc.draw_series(std::iter::empty::<PathElement<(u64, f64)>>())
            .map_err(err)?
            .label(*name)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 22, y)], colour.stroke_width(3)));
    }
    for (_, colour, width, line) in lines.into_iter().rev() {
        cc.draw_series(LineSeries::new(line, colour.filled().stroke_width(width)).point_size(dots))
            .map_err(err)?;
    }
    cc.configure_series_labels()
        .position(if chart.maximize {
            SeriesLabelPosition::LowerRight
        } else {
            SeriesLabelPosition::UpperRight
        })
        .label_font(("sans-serif", 14))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(160, 160, 160))
        .draw()
        .map_err(err)?;
    root.present().map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn points(n: u64) -> Vec<Point> {
        (1..=n)
            .map(|g| {
                let best = 10f64.powf(2.0 - g as f64 / 4.0);
                Point {
                    generation: g,
                    best,
                    mean: 3.0 * best,
                    median: 2.0 * best,
                }
            })
            .collect()
    }

    /// Renders into a buffer; returns the RGB pixels.
    fn render(chart: &Chart) -> Vec<u8> {
        let (w, h) = SIZE;
        let mut buf = vec![0u8; (w * h * 3) as usize];
        {
            let root = BitMapBackend::with_buffer(&mut buf, SIZE).into_drawing_area();
            paint(root, chart).unwrap();
        }
        buf
    }

    /// Pixels clearly darker than white in the rectangle [x0, x1) x [y0, y1).
    fn ink(buf: &[u8], (x0, x1): (u32, u32), (y0, y1): (u32, u32)) -> usize {
        let w = SIZE.0;
        (y0..y1)
            .flat_map(|y| (x0..x1).map(move |x| ((y * w + x) * 3) as usize))
            .filter(|&i| buf[i..i + 3].iter().any(|&c| c < 160))
            .count()
    }

    #[test]
    fn the_plot_has_a_title_axis_labels_and_tick_labels_in_its_margins() {
        let pts = points(30);
        let chart = Chart {
            run_id: "sphere-test",
            maximize: false,
            points: &pts,
        };
        let buf = render(&chart);
        let (w, h) = SIZE;
        // The title, above the plotting area.
        assert!(ink(&buf, (0, w), (0, 40)) > 200, "no title");
        // The rotated y description, in the leftmost strip of the y label area.
        assert!(ink(&buf, (0, 40), (60, h - 80)) > 100, "no y axis label");
        // The tick numbers and "generation", under the x axis.
        assert!(
            ink(&buf, (120, w), (h - 60, h)) > 200,
            "no x tick labels or x label"
        );

        // Text changes the picture: a title of its own, and a label for the other direction.
        let other = render(&Chart {
            run_id: "",
            maximize: true,
            ..chart
        });
        assert_ne!(buf, other);
        assert_eq!(
            Axis::of(&chart).label,
            "fitness, log10 scale (lower is better)"
        );
        assert_eq!(
            Axis::of(&Chart {
                maximize: true,
                ..chart
            })
            .label,
            "fitness (higher is better)"
        );
    }

    #[test]
    fn the_plot_is_written_atomically_and_copes_with_one_generation_and_unknown_means() {
        let dir = std::env::temp_dir().join(format!("plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("fitness.png");
        let mut pts = points(3);
        pts[0].mean = f64::NAN;
        pts[0].median = f64::NAN;
        for n in [1, 3] {
            let chart = Chart {
                run_id: "r",
                maximize: false,
                points: &pts[..n],
            };
            draw(&path, &chart).unwrap();
            let png = std::fs::read(&path).unwrap();
            assert_eq!(&png[1..4], b"PNG");
        }
        // Negative values: a linear axis.
        let neg: Vec<Point> = points(5)
            .into_iter()
            .map(|p| Point { best: -p.best, ..p })
            .collect();
        let chart = Chart {
            run_id: "r",
            maximize: false,
            points: &neg,
        };
        assert!(!Axis::of(&chart).log);
        draw(&path, &chart).unwrap();
        let left: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(left, vec![std::ffi::OsString::from("fitness.png")]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn tick_numbers_are_short() {
        let cases = [
            (0.0, "0"),
            (1.0, "1"),
            (0.5, "0.5"),
            (123.456, "123"),
            (31.6227766, "31.6"),
            (12345.0, "12345"),
            (-2.25, "-2.25"),
            (1e-8, "1e-8"),
            (2.5e-7, "2.5e-7"),
            (123456.0, "1.23e5"),
        ];
        for (v, s) in cases {
            assert_eq!(number(v), s, "{v}");
        }
        // A linear axis: as many decimals as its span needs, and no rounding noise at 0.
        let axis = |lo: f64, hi: f64| Axis {
            log: false,
            label: String::new(),
            lo,
            hi,
        };
        assert_eq!(axis(0.0, 1000.0).tick(250.0), "250");
        assert_eq!(axis(-1.0, 1.0).tick(5.551115123125783e-17), "0");
        assert_eq!(axis(-1.0, 1.0).tick(0.25), "0.25");
        assert_eq!(axis(1000.1, 1000.3).tick(1000.125), "1000.125");
        assert_eq!(axis(0.0, 2e-7).tick(1e-7), "1e-7");
    }
}
