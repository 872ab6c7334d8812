//! Small SVG plots (no plotting dependency): top-down foot paths, contact timelines, and values
//! over time.

use std::fmt::Write as _;

/// A polyline or dot series in data coordinates.
pub struct Series<'a> {
    /// Legend label.
    pub label: &'a str,
    /// CSS colour.
    pub colour: &'a str,
    /// Points (x, y) in data units.
    pub points: Vec<(f32, f32)>,
    /// Dots instead of a line.
    pub dots: bool,
}

/// An x-y plot with equal axis scales (for top-down views), as SVG text.
pub fn xy_plot(title: &str, x_label: &str, y_label: &str, series: &[Series]) -> String {
    let all: Vec<(f32, f32)> =
        series.iter().flat_map(|s| s.points.iter().copied()).filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
    let (mut x0, mut x1, mut y0, mut y1) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
    for (x, y) in &all {
        x0 = x0.min(*x);
        x1 = x1.max(*x);
        y0 = y0.min(*y);
        y1 = y1.max(*y);
    }
    if all.is_empty() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    let span = (x1 - x0).max(y1 - y0).max(0.5) * 1.1;
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    let (size, margin) = (520.0, 50.0);
    let map = |x: f32, y: f32| {
        (margin + (x - cx + span / 2.0) / span * size, margin + size - (y - cy + span / 2.0) / span * size)
    };
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{margin}\" y=\"20\" font-size=\"14\">{title}</text>\n<rect x=\"{margin}\" y=\"{margin}\" width=\"{size}\" height=\"{size}\" fill=\"none\" stroke=\"#999\"/>\n<text x=\"{xl}\" y=\"{yl}\" text-anchor=\"middle\">{x_label} (span {span:.2} m)</text>\n<text x=\"14\" y=\"{ym}\" transform=\"rotate(-90 14 {ym})\" text-anchor=\"middle\">{y_label}</text>\n",
        w = size + 2.0 * margin + 160.0,
        h = size + 2.0 * margin,
        xl = margin + size / 2.0,
        yl = size + margin + 30.0,
        ym = margin + size / 2.0,
    );
    draw_series(&mut svg, series, map, margin + size + 15.0, margin);
    svg.push_str("</svg>\n");
    svg
}

/// Rows of on/off states over frames (contact timelines), as SVG text.
pub fn timeline(title: &str, rows: &[(&str, &str, Vec<bool>)]) -> String {
    let frames = rows.iter().map(|r| r.2.len()).max().unwrap_or(1).max(1);
    let (width, row_h, left) = (800.0f32, 22.0f32, 150.0f32);
    let scale = width / frames as f32;
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{}\" height=\"{}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"10\" y=\"18\" font-size=\"14\">{title}</text>\n",
        left + width + 20.0,
        40.0 + row_h * rows.len() as f32 + 30.0
    );
    for (i, (label, colour, states)) in rows.iter().enumerate() {
        let y = 30.0 + row_h * i as f32;
        let _ = writeln!(svg, "<text x=\"10\" y=\"{}\">{label}</text>", y + 14.0);
        let mut start = None;
        for (t, on) in states.iter().copied().chain(std::iter::once(false)).enumerate() {
            match (on, start) {
                (true, None) => start = Some(t),
                (false, Some(s)) => {
                    let _ = writeln!(
                        svg,
                        "<rect x=\"{:.1}\" y=\"{y}\" width=\"{:.1}\" height=\"{}\" fill=\"{colour}\"/>",
                        left + s as f32 * scale,
                        (t - s) as f32 * scale,
                        row_h - 6.0
                    );
                    start = None;
                }
                _ => {}
            }
        }
    }
    let _ = writeln!(
        svg,
        "<text x=\"{left}\" y=\"{}\">frame 0 .. {frames} (filled = contact)</text>",
        40.0 + row_h * rows.len() as f32 + 10.0
    );
    svg.push_str("</svg>\n");
    svg
}

/// A plot of values over a quantity (own scale per axis, e.g. speed over time), as SVG text.
pub fn line_plot(title: &str, x_label: &str, y_label: &str, series: &[Series]) -> String {
    let all: Vec<(f32, f32)> =
        series.iter().flat_map(|s| s.points.iter().copied()).filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
    let x0 = all.iter().map(|p| p.0).fold(f32::MAX, f32::min).min(0.0);
    let x1 = all.iter().map(|p| p.0).fold(f32::MIN, f32::max).max(x0 + 1.0);
    let y0 = all.iter().map(|p| p.1).fold(f32::MAX, f32::min).min(0.0);
    let y1 = all.iter().map(|p| p.1).fold(f32::MIN, f32::max).max(y0 + 0.5) * 1.05;
    let (width, height, margin) = (640.0, 300.0, 50.0);
    let map = |x: f32, y: f32| (margin + (x - x0) / (x1 - x0) * width, margin + height - (y - y0) / (y1 - y0) * height);
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{margin}\" y=\"20\" font-size=\"14\">{title}</text>\n<rect x=\"{margin}\" y=\"{margin}\" width=\"{width}\" height=\"{height}\" fill=\"none\" stroke=\"#999\"/>\n<text x=\"{xl}\" y=\"{yl}\" text-anchor=\"middle\">{x_label} ({x0:.1} .. {x1:.1})</text>\n<text x=\"14\" y=\"{ym}\" transform=\"rotate(-90 14 {ym})\" text-anchor=\"middle\">{y_label} ({y0:.1} .. {y1:.1})</text>\n",
        w = width + 2.0 * margin + 190.0,
        h = height + 2.0 * margin,
        xl = margin + width / 2.0,
        yl = height + margin + 30.0,
        ym = margin + height / 2.0,
    );
    draw_series(&mut svg, series, map, margin + width + 15.0, margin);
    svg.push_str("</svg>\n");
    svg
}

/// Draws each series (dots or a polyline) through `map` and its legend entry at `(lx, top)`.
fn draw_series(svg: &mut String, series: &[Series], map: impl Fn(f32, f32) -> (f32, f32), lx: f32, top: f32) {
    for (i, s) in series.iter().enumerate() {
        if s.dots {
            for (x, y) in &s.points {
                let (px, py) = map(*x, *y);
                let _ = writeln!(
                    svg,
                    "<circle cx=\"{px:.1}\" cy=\"{py:.1}\" r=\"2.5\" fill=\"{}\" fill-opacity=\"0.6\"/>",
                    s.colour
                );
            }
        } else {
            let path: Vec<String> = s
                .points
                .iter()
                .map(|(x, y)| {
                    let (px, py) = map(*x, *y);
                    format!("{px:.1},{py:.1}")
                })
                .collect();
            let _ = writeln!(
                svg,
                "<polyline points=\"{}\" fill=\"none\" stroke=\"{}\" stroke-width=\"1.5\"/>",
                path.join(" "),
                s.colour
            );
        }
        let ly = top + 20.0 * i as f32 + 10.0;
        let _ = writeln!(
            svg,
            "<rect x=\"{lx}\" y=\"{}\" width=\"12\" height=\"12\" fill=\"{}\"/><text x=\"{}\" y=\"{}\">{}</text>",
            ly - 10.0,
            s.colour,
            lx + 18.0,
            ly,
            s.label
        );
    }
}
