//! Line charts as SVG text (a training run's loss curve): axes with their ranges, one polyline
//! per series and a legend, readable in any browser and small enough to keep beside a run.

/// One line of a chart: its name, colour (any SVG colour) and points (x, y).
pub struct Series<'a> {
    pub name: &'a str,
    pub colour: &'a str,
    pub points: &'a [(f64, f64)],
}

const W: f64 = 640.0;
const H: f64 = 360.0;
const LEFT: f64 = 70.0;
const RIGHT: f64 = 20.0;
const TOP: f64 = 40.0;
const BOTTOM: f64 = 50.0;

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// A chart of `series` (non-finite points left out) with `y` on a log scale when `log_y` and
/// every y is positive.
pub fn line_chart_svg(title: &str, x_label: &str, y_label: &str, series: &[Series<'_>], log_y: bool) -> String {
    let finite = |p: &&(f64, f64)| p.0.is_finite() && p.1.is_finite();
    let all: Vec<(f64, f64)> = series.iter().flat_map(|s| s.points.iter().filter(finite).copied()).collect();
    let log = log_y && !all.is_empty() && all.iter().all(|p| p.1 > 0.0);
    let fy = |y: f64| if log { y.log10() } else { y };
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in &all {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(fy(y)), y1.max(fy(y)));
    }
    if all.is_empty() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        y1 = y0 + 1.0;
    }
    let px = |x: f64| LEFT + (x - x0) / (x1 - x0) * (W - LEFT - RIGHT);
    let py = |y: f64| H - BOTTOM - (fy(y) - y0) / (y1 - y0) * (H - TOP - BOTTOM);
    let shown = |v: f64| if log { 10f64.powf(v) } else { v };
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{W}\" height=\"{H}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <text x=\"{}\" y=\"22\" text-anchor=\"middle\" font-size=\"14\">{}</text>\n\
         <line x1=\"{LEFT}\" y1=\"{b}\" x2=\"{r}\" y2=\"{b}\" stroke=\"black\"/>\n\
         <line x1=\"{LEFT}\" y1=\"{TOP}\" x2=\"{LEFT}\" y2=\"{b}\" stroke=\"black\"/>\n",
        W / 2.0,
        escape(title),
        b = H - BOTTOM,
        r = W - RIGHT,
    );
    // Ticks: the ends and the middle of each axis.
    for k in 0..=2 {
        let t = f64::from(k) / 2.0;
        let (x, y) = (x0 + t * (x1 - x0), y0 + t * (y1 - y0));
        let (sx, sy) = (px(x), H - BOTTOM - t * (H - TOP - BOTTOM));
        svg += &format!(
            "<text x=\"{sx:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>\n\
             <text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>\n",
            H - BOTTOM + 16.0,
            short(x),
            LEFT - 6.0,
            sy + 4.0,
            short(shown(y)),
        );
    }
    svg += &format!(
        "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>\n\
         <text x=\"16\" y=\"{:.1}\" text-anchor=\"middle\" transform=\"rotate(-90 16 {:.1})\">{}{}</text>\n",
        (LEFT + W - RIGHT) / 2.0,
        H - 12.0,
        escape(x_label),
        (TOP + H - BOTTOM) / 2.0,
        (TOP + H - BOTTOM) / 2.0,
        escape(y_label),
        if log { " (log)" } else { "" },
    );
    for (i, s) in series.iter().enumerate() {
        let points: Vec<String> =
            s.points.iter().filter(finite).map(|&(x, y)| format!("{:.1},{:.1}", px(x), py(y))).collect();
        svg += &format!(
            "<polyline fill=\"none\" stroke=\"{}\" stroke-width=\"1.5\" points=\"{}\"/>\n\
             <text x=\"{:.1}\" y=\"{:.1}\" fill=\"{}\" text-anchor=\"end\">{}</text>\n",
            s.colour,
            points.join(" "),
            W - RIGHT - 4.0,
            TOP + 14.0 + 16.0 * i as f64,
            s.colour,
            escape(s.name),
        );
    }
    svg + "</svg>\n"
}

/// A number in at most four significant digits.
fn short(v: f64) -> String {
    if v != 0.0 && (v.abs() < 1e-3 || v.abs() >= 1e5) {
        format!("{v:.2e}")
    } else {
        format!("{:.4}", v).trim_end_matches('0').trim_end_matches('.').to_owned()
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn a_chart_draws_every_finite_point_of_every_series_inside_its_plot() {
        let loss: Vec<(f64, f64)> = (1..=50).map(|i| (f64::from(i), 1.0 / f64::from(i))).collect();
        let mut gaps = loss.clone();
        gaps[3].1 = f64::NAN;
        let svg = line_chart_svg(
            "loss <train>",
            "iteration",
            "BCE",
            &[
                Series { name: "per iteration", colour: "#999", points: &gaps },
                Series { name: "mean of 10", colour: "black", points: &loss[9..] },
            ],
            true,
        );
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert!(svg.contains("loss &lt;train&gt;") && svg.contains("BCE (log)"));
        let lines: Vec<&str> = svg.lines().filter(|l| l.starts_with("<polyline")).collect();
        assert_eq!(lines.len(), 2);
        let counts: Vec<usize> = lines
            .iter()
            .map(|l| l.split("points=\"").nth(1).unwrap().split('"').next().unwrap().split(' ').count())
            .collect();
        assert_eq!(counts, vec![49, 41]);
        for l in lines {
            for p in l.split("points=\"").nth(1).unwrap().split('"').next().unwrap().split(' ') {
                let (x, y) = p.split_once(',').unwrap();
                let (x, y): (f64, f64) = (x.parse().unwrap(), y.parse().unwrap());
                assert!(
                    (LEFT - 0.1..=W - RIGHT + 0.1).contains(&x) && (TOP - 0.1..=H - BOTTOM + 0.1).contains(&y),
                    "{p}"
                );
            }
        }
        // Nothing to draw still makes a chart.
        assert!(line_chart_svg("empty", "x", "y", &[], false).contains("</svg>"));
    }
}
