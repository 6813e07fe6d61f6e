//! Line plots as SVG (the loss, learning-rate, recall@K and memory curves), drawn by
//! `plotters`: round tick values, whole-number ticks on an axis that counts (epochs, K),
//! a legend naming each series, text as SVG text.

use plotters::coord::combinators::LogCoord;
use plotters::coord::ranged1d::{Ranged, ValueFormatter};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

/// One named series of (x, y) points.
pub struct Series<'a> {
    pub name: &'a str,
    pub points: Vec<(f64, f64)>,
}

const COLOURS: [RGBColor; 6] = [
    RGBColor(0x1f, 0x77, 0xb4),
    RGBColor(0xd6, 0x27, 0x28),
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0xff, 0x7f, 0x0e),
    RGBColor(0x94, 0x67, 0xbd),
    RGBColor(0x8c, 0x56, 0x4b),
];

/// A tick value as a person writes it: `0.2`, not `0.2000` or `0.19999999`.
fn tick(v: f64) -> String {
    let s = format!("{:.6}", v);
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.to_string()
    }
}

/// The smallest and largest finite value of `values`, widened where they meet.
fn span(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(v), h.max(v))
        });
    match (lo.is_finite(), hi - lo) {
        (false, _) => (0.0, 1.0),
        (true, d) if d < 1e-12 => (lo - 0.5, hi + 0.5),
        _ => (lo, hi),
    }
}

/// A line plot as an SVG document. Where every x is a whole number (a count: epochs, K)
/// the x ticks are whole numbers; `log_y` puts y on a log scale (learning rates).
pub fn line_plot_svg(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    log_y: bool,
) -> String {
    let finite = |p: &&(f64, f64)| p.0.is_finite() && p.1.is_finite() && (!log_y || p.1 > 0.0);
    let points = || series.iter().flat_map(|s| s.points.iter()).filter(finite);
    let (x0, x1) = span(points().map(|p| p.0));
    let (y0, y1) = span(points().map(|p| p.1));
    let counts = points().all(|p| p.0.fract() == 0.0);
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (640, 400)).into_drawing_area();
        let axes = Axes {
            title,
            x_label,
            y_label,
            counts,
            x: x0..x1,
        };
        let drawn = if log_y {
            let (lo, hi) = if y1 / y0 < 1.5 {
                (y0 / 2.0, y1 * 2.0)
            } else {
                (y0, y1)
            };
            axes.draw(&root, LogCoord::from((lo..hi).log_scale()), series, finite)
        } else {
            let pad = (y1 - y0) * 0.05;
            axes.draw(
                &root,
                RangedCoordf64::from(y0 - pad..y1 + pad),
                series,
                finite,
            )
        };
        // Drawing into a string fails only on a bug of ours (an empty range).
        drawn.expect("the plot draws into its string");
    }
    svg
}

struct Axes<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    counts: bool,
    x: std::ops::Range<f64>,
}

impl Axes<'_> {
    fn draw<Y>(
        &self,
        root: &DrawingArea<SVGBackend, plotters::coord::Shift>,
        y: Y,
        series: &[Series],
        finite: impl Fn(&&(f64, f64)) -> bool,
    ) -> Result<(), Box<dyn std::error::Error + '_>>
    where
        Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
    {
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(42)
            .y_label_area_size(64)
            .build_cartesian_2d(self.x.clone(), y)?;
        // A count axis: at most one tick per whole number, so every step is a whole one.
        let x_ticks = if self.counts {
            ((self.x.end - self.x.start) as usize + 1).min(10)
        } else {
            10
        };
        let whole = self.counts;
        chart
            .configure_mesh()
            .x_desc(self.x_label)
            .y_desc(self.y_label)
            .x_labels(x_ticks)
            .y_labels(8)
            .x_label_formatter(&|v| {
                if whole && v.fract() != 0.0 {
                    String::new()
                } else {
                    tick(*v)
                }
            })
            .y_label_formatter(&|v| tick(*v))
            .draw()?;
        for (k, s) in series.iter().enumerate() {
            let colour = COLOURS[k % COLOURS.len()];
            let line = s.points.iter().filter(|p| finite(p)).copied();
            chart
                .draw_series(LineSeries::new(line, colour.stroke_width(2)))?
                .label(s.name)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The text of every `<text>` element, in order.
    fn texts(svg: &str) -> Vec<String> {
        svg.split("<text")
            .skip(1)
            .map(|t| {
                let body = &t[t.find('>').unwrap() + 1..];
                body[..body.find("</text>").unwrap()].trim().to_string()
            })
            .collect()
    }

    fn recall_like() -> Vec<Series<'static>> {
        vec![
            Series {
                name: "recall@K <20 m>",
                points: (1..=25).map(|k| (k as f64, 1.0 - 0.5 / k as f64)).collect(),
            },
            Series {
                name: "chance",
                points: (1..=25).map(|k| (k as f64, k as f64 / 100.0)).collect(),
            },
        ]
    }

    #[test]
    fn a_count_axis_has_whole_ticks_and_values_read_round() {
        let svg = line_plot_svg("recall", "K", "recall", &recall_like(), false);
        let t = texts(&svg);
        // Title, axis names, then the ticks; the legend names both series, escaped.
        assert!(
            t.contains(&"recall".to_string()) && t.contains(&"K".to_string()),
            "{t:?}"
        );
        assert!(t.iter().any(|s| s == "recall@K &lt;20 m&gt;") && t.contains(&"chance".into()));
        let numbers: Vec<f64> = t.iter().filter_map(|s| s.parse().ok()).collect();
        assert!(numbers.len() >= 8, "{t:?}");
        // Every tick is written with at most two decimals, and the x ticks (past 1) are
        // whole numbers.
        assert!(
            t.iter()
                .filter(|s| s.parse::<f64>().is_ok())
                .all(|s| { s.split('.').nth(1).is_none_or(|d| d.len() <= 2) }),
            "{t:?}"
        );
        assert!(numbers.iter().any(|&v| v == 5.0 || v == 10.0), "{t:?}");
        // Each series in its colour: its line with every point, and its legend mark.
        for colour in ["#1F77B4", "#D62728"] {
            let lines: Vec<&str> = svg
                .split("<polyline")
                .filter(|l| l.contains(&format!("stroke=\"{colour}\"")))
                .collect();
            assert_eq!(lines.len(), 2, "{colour}");
            let points = lines[0]
                .split("points=\"")
                .nth(1)
                .unwrap()
                .split('"')
                .next()
                .unwrap();
            assert_eq!(points.split_whitespace().count(), 25, "{colour}");
        }
    }

    #[test]
    fn a_short_count_axis_still_ticks_whole_numbers() {
        // Three epochs; the losses in the hundreds tick on whole numbers too, so a
        // fractional tick could only be the epoch axis's.
        let s = [Series {
            name: "loss",
            points: vec![(1.0, 300.0), (2.0, 200.0), (3.0, 150.0)],
        }];
        let t = texts(&line_plot_svg("loss", "epoch", "loss", &s, false));
        let ticks: Vec<f64> = t.iter().filter_map(|s| s.parse().ok()).collect();
        assert!(ticks.iter().all(|v| v.fract() == 0.0), "{t:?}");
        for want in ["1", "2", "3"] {
            assert!(t.iter().any(|s| s == want), "x tick {want} in {t:?}");
        }
    }

    #[test]
    fn log_y_and_degenerate_series_draw() {
        let lr = [Series {
            name: "lr",
            points: (0..50).map(|i| (i as f64, 1e-4 * 0.9f64.powi(i))).collect(),
        }];
        let t = texts(&line_plot_svg("lr", "epoch", "learning rate", &lr, true));
        assert!(t.iter().any(|s| s.starts_with("0.0000")), "{t:?}");
        // One point, NaN, and nothing at all still give a document.
        for points in [vec![(0.0, 3.0)], vec![(f64::NAN, 1.0)], vec![]] {
            let svg = line_plot_svg("t", "x", "y", &[Series { name: "a", points }], false);
            assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        }
    }
}
