//! Charts for run reports, drawn with the built-in [`font`]: a line chart with
//! a logarithmic y axis (decade ticks), a linear x axis (1-2-5 ticks), axis labels, a title
//! and a legend ([`log_line_chart`]), and a figure that puts a vertical colour bar with
//! labelled ticks beside a picture ([`with_colour_bar`]), and scatter panels with equal
//! scales on both axes and the contours of 2-D Gaussians ([`scatter_panel`], [`ellipse`]).
//!
//! Data coordinates map to pixels linearly, `px = left + (x − x_lo) / (x_hi − x_lo) · width`
//! with `x_lo`, `x_hi` the data's x range widened by 2% each side, and on the log axis
//! `py = bottom − (log10 y − e_lo) / (e_hi − e_lo) · height`, where `e_lo`, `e_hi` are the
//! whole decades around the data. Values `y ≤ 0` have no place on a log axis: they break a
//! series' line instead of being drawn.

use crate::font::{self, Direction};
use image::{Rgb, RgbImage};

/// Page colour.
pub const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);
/// Text, frame and tick colour.
pub const INK: Rgb<u8> = Rgb([25, 25, 25]);
/// Grid lines at major ticks.
pub const GRID: Rgb<u8> = Rgb([226, 226, 226]);
/// Distinct line colours (Tableau 10), for series in order.
pub const PALETTE: [Rgb<u8>; 10] = [
    Rgb([31, 119, 180]),
    Rgb([255, 127, 14]),
    Rgb([44, 160, 44]),
    Rgb([214, 39, 40]),
    Rgb([148, 103, 189]),
    Rgb([140, 86, 75]),
    Rgb([227, 119, 194]),
    Rgb([127, 127, 127]),
    Rgb([188, 189, 34]),
    Rgb([23, 190, 207]),
];

/// The colour of series `k`: `PALETTE` for the first ten, then hues a golden angle apart
/// (0.618 of a turn per step) at three lightness and three saturation levels in turn, so
/// that colours do not repeat however many series a chart has (the first 64 stay at least
/// 12 apart in RGB, the first 20 at least 25, and all well away from the white page).
pub fn series_colour(k: usize) -> Rgb<u8> {
    if let Some(&c) = PALETTE.get(k) {
        return c;
    }
    let i = k - PALETTE.len();
    let hue = (0.07 + i as f64 * 0.618_033_988_749_895).fract();
    let lightness = [0.42, 0.58, 0.32][i % 3];
    let saturation = [0.75, 0.65, 0.85][(i / 3) % 3];
    hsl_to_rgb(hue, saturation, lightness)
}

/// HSL (each in [0, 1]; hue in turns) to 8-bit RGB.
fn hsl_to_rgb(h: f64, s: f64, l: f64) -> Rgb<u8> {
    let q = if l < 0.5 {
        l * (1.0 + s)
    } else {
        l + s - l * s
    };
    let p = 2.0 * l - q;
    let channel = |t: f64| {
        let t = t.rem_euclid(1.0);
        let v = if t < 1.0 / 6.0 {
            p + (q - p) * 6.0 * t
        } else if t < 0.5 {
            q
        } else if t < 2.0 / 3.0 {
            p + (q - p) * (2.0 / 3.0 - t) * 6.0
        } else {
            p
        };
        (v * 255.0).round().clamp(0.0, 255.0) as u8
    };
    Rgb([channel(h + 1.0 / 3.0), channel(h), channel(h - 1.0 / 3.0)])
}

/// Font scale of tick values, axis labels and legend entries (5×7 glyphs drawn 10×14).
const LABEL_SCALE: u32 = 2;
/// Font scale of titles.
const TITLE_SCALE: u32 = 3;

/// Horizontal placement of a label relative to its anchor point.
#[derive(Clone, Copy, Debug)]
pub enum Align {
    /// The anchor is the label's left edge.
    Left,
    /// The anchor is the label's centre.
    Centre,
    /// The anchor is the label's right edge.
    Right,
}

/// Draws one line of upright `text` whose vertical middle is `y` and whose left edge,
/// centre or right edge (per `align`) is `x`.
pub fn label(img: &mut RgbImage, x: i64, y: i64, text: &str, scale: u32, align: Align) {
    let (w, h) = font::text_size(text, scale);
    let left = match align {
        Align::Left => x,
        Align::Centre => x - i64::from(w) / 2,
        Align::Right => x - i64::from(w),
    };
    font::draw_text(
        img,
        left,
        y - i64::from(h) / 2,
        text,
        scale,
        INK,
        Direction::Right,
    );
}

/// One line of a chart.
#[derive(Clone, Debug)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// Line colour.
    pub colour: Rgb<u8>,
    /// Line width, pixels.
    pub width: u32,
    /// (x, y) points in drawing order; a point with `y ≤ 0` or non-finite `y` is skipped and
    /// breaks the line.
    pub points: Vec<(f64, f64)>,
}

/// A line chart with a log-scale y axis.
#[derive(Clone, Debug)]
pub struct LogChart<'a> {
    /// Title above the chart.
    pub title: &'a str,
    /// Label under the x axis.
    pub x_label: &'a str,
    /// Label beside the y axis (drawn bottom to top).
    pub y_label: &'a str,
    /// Lines, drawn in order (later ones on top); the legend lists them in the same order.
    pub series: &'a [Series],
    /// Picture width and height, pixels.
    pub size: (u32, u32),
    /// Smallest x tick step (1 for iteration counts, so ticks fall on whole iterations).
    pub min_x_step: f64,
}

/// The pixel rectangle of a chart's plotting area.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    /// Left edge (x of the y axis).
    pub left: i64,
    /// Top edge.
    pub top: i64,
    /// Right edge.
    pub right: i64,
    /// Bottom edge (y of the x axis).
    pub bottom: i64,
}

/// Ticks on [`lo`, `hi`] at multiples of a step of 1, 2 or 5 × 10ⁿ (at least `min_step`)
/// chosen so that there are at most about `target` + 1 of them. Returns (ticks, step).
pub fn nice_ticks(lo: f64, hi: f64, target: usize, min_step: f64) -> (Vec<f64>, f64) {
    let raw = ((hi - lo) / target.max(1) as f64).max(min_step).max(1e-300);
    let decade = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * decade)
        .find(|s| *s >= raw * (1.0 - 1e-9))
        .unwrap_or(10.0 * decade);
    let first = (lo / step - 1e-9).ceil() as i64;
    let last = (hi / step + 1e-9).floor() as i64;
    ((first..=last).map(|k| k as f64 * step).collect(), step)
}

/// A linear tick value with as many decimals as its `step` needs (`0.25` for step 0.05,
/// `40` for step 20).
pub fn format_tick(value: f64, step: f64) -> String {
    let decimals = (-step.log10().floor()).max(0.0) as usize;
    let text = format!("{value:.decimals$}");
    // "-0" and "-0.0" read as zero.
    if text
        .trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        text.trim_start_matches('-').to_string()
    } else {
        text
    }
}

/// How a log axis writes its values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PowerStyle {
    /// `0.02`, `1`, `500`: for axes within 10⁻² to 10³.
    Plain,
    /// `2e-5`, `1e0`, `1e6`.
    Exponent,
}

impl PowerStyle {
    /// Plain when every decade of `[e_lo, e_hi]` lies within 10⁻² to 10³, so that one axis
    /// never mixes the two styles.
    pub fn for_decades(e_lo: i32, e_hi: i32) -> Self {
        if e_lo >= -2 && e_hi <= 3 {
            PowerStyle::Plain
        } else {
            PowerStyle::Exponent
        }
    }
}

/// `mantissa · 10^exponent` for a log axis in `style`.
pub fn format_power(mantissa: u32, exponent: i32, style: PowerStyle) -> String {
    if style == PowerStyle::Plain {
        format_tick(
            f64::from(mantissa) * 10f64.powi(exponent),
            10f64.powi(exponent),
        )
    } else {
        format!("{mantissa}e{exponent}")
    }
}

/// Whole decades `[e_lo, e_hi]` (as exponents, `e_lo < e_hi`) that hold every positive value
/// of `values`; `None` when there is none.
pub fn decade_range(values: impl Iterator<Item = f64>) -> Option<(i32, i32)> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| *v > 0.0 && v.is_finite()) {
        lo = lo.min(v.log10());
        hi = hi.max(v.log10());
    }
    if !lo.is_finite() {
        return None;
    }
    let (e_lo, mut e_hi) = (lo.floor() as i32, hi.ceil() as i32);
    if e_hi <= e_lo {
        e_hi = e_lo + 1;
    }
    Some((e_lo, e_hi))
}

/// Draws `chart`. With no positive value at all the axes are drawn with "no data" inside.
pub fn log_line_chart(chart: &LogChart) -> RgbImage {
    let (w, h) = chart.size;
    let mut img = RgbImage::from_pixel(w, h, BACKGROUND);
    let (_, line) = font::text_size("0", LABEL_SCALE);
    let line = i64::from(line);

    // Legend box on the right, as wide as its longest entry.
    let swatch = 28i64;
    let pad = 10i64;
    let longest = chart
        .series
        .iter()
        .map(|s| font::text_size(&s.name, LABEL_SCALE).0)
        .max()
        .unwrap_or(0);
    let legend_w = if chart.series.is_empty() {
        0
    } else {
        2 * pad + swatch + 8 + i64::from(longest)
    };
    let frame = Frame {
        left: 16 + line + 12 + i64::from(font::text_size("1e-10", LABEL_SCALE).0) + 10,
        top: 20 + i64::from(font::text_size("T", TITLE_SCALE).1) + 20,
        right: i64::from(w) - 20 - legend_w - if legend_w > 0 { 20 } else { 0 },
        bottom: i64::from(h) - (12 + line + 14 + line + 12),
    };
    let (pw, ph) = (
        (frame.right - frame.left) as f64,
        (frame.bottom - frame.top) as f64,
    );

    let xs = chart
        .series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.0));
    let (mut x_lo, mut x_hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    if !x_lo.is_finite() {
        (x_lo, x_hi) = (0.0, 1.0);
    }
    if x_hi - x_lo < chart.min_x_step.max(1e-12) {
        // A single x: centre it.
        let half = chart.min_x_step.max(1.0);
        (x_lo, x_hi) = (x_lo - half, x_hi + half);
    }
    // 2% margins, so that markers at the ends show whole.
    let margin = 0.02 * (x_hi - x_lo);
    let (view_lo, view_hi) = (x_lo - margin, x_hi + margin);
    let decades = decade_range(
        chart
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.1)),
    );
    let (e_lo, e_hi) = decades.unwrap_or((-1, 1));
    let to_px = |x: f64, y: f64| {
        (
            frame.left as f64 + (x - view_lo) / (view_hi - view_lo) * pw,
            frame.bottom as f64 - (y.log10() - f64::from(e_lo)) / f64::from(e_hi - e_lo) * ph,
        )
    };

    // Grid and ticks first, so that lines lie on top.
    let n_decades = e_hi - e_lo;
    let style = PowerStyle::for_decades(e_lo, e_hi);
    let label_every = (n_decades + 9) / 10;
    for e in e_lo..=e_hi {
        let (_, y) = to_px(x_lo, 10f64.powi(e));
        let y = y.round() as i64;
        hline(&mut img, frame.left, frame.right, y, GRID);
        font::fill(&mut img, frame.left - 7, y, 7, 1, INK);
        if (e - e_lo) % label_every == 0 {
            label(
                &mut img,
                frame.left - 10,
                y,
                &format_power(1, e, style),
                LABEL_SCALE,
                Align::Right,
            );
        }
        if e < e_hi && n_decades <= 8 {
            for m in 2..10u32 {
                let (_, y) = to_px(x_lo, f64::from(m) * 10f64.powi(e));
                let y = y.round() as i64;
                font::fill(&mut img, frame.left - 4, y, 4, 1, INK);
                // With a single decade the 2 and 5 carry labels too.
                if n_decades == 1 && (m == 2 || m == 5) {
                    hline(&mut img, frame.left, frame.right, y, GRID);
                    label(
                        &mut img,
                        frame.left - 10,
                        y,
                        &format_power(m, e, style),
                        LABEL_SCALE,
                        Align::Right,
                    );
                }
            }
        }
    }
    let (xticks, xstep) = nice_ticks(x_lo, x_hi, 8, chart.min_x_step);
    for &t in &xticks {
        let (x, _) = to_px(t, 1.0);
        let x = x.round() as i64;
        vline(&mut img, x, frame.top, frame.bottom, GRID);
        font::fill(&mut img, x, frame.bottom, 1, 7, INK);
        label(
            &mut img,
            x,
            frame.bottom + 12 + line / 2,
            &format_tick(t, xstep),
            LABEL_SCALE,
            Align::Centre,
        );
    }
    rectangle(&mut img, frame, INK);

    // Labels and title.
    let mid_x = (frame.left + frame.right) / 2;
    label(
        &mut img,
        mid_x,
        frame.bottom + 12 + line + 14 + line / 2,
        chart.x_label,
        LABEL_SCALE,
        Align::Centre,
    );
    let (yl_w, _) = font::text_size(chart.y_label, LABEL_SCALE);
    font::draw_text(
        &mut img,
        16,
        (frame.top + frame.bottom) / 2 - i64::from(yl_w) / 2,
        chart.y_label,
        LABEL_SCALE,
        INK,
        Direction::Up,
    );
    let title_scale = fitting_scale(chart.title, w - 20);
    let (_, th) = font::text_size(chart.title, title_scale);
    label(
        &mut img,
        i64::from(w) / 2,
        20 + i64::from(th) / 2,
        chart.title,
        title_scale,
        Align::Centre,
    );
    if decades.is_none() {
        label(
            &mut img,
            mid_x,
            (frame.top + frame.bottom) / 2,
            "no data",
            LABEL_SCALE,
            Align::Centre,
        );
    }

    // The lines, clipped to the frame; markers where points are few enough to tell apart.
    let few = chart
        .series
        .iter()
        .map(|s| s.points.len())
        .max()
        .unwrap_or(0)
        <= 40;
    for s in chart.series {
        let mut last: Option<(f64, f64)> = None;
        for &(x, y) in &s.points {
            if !(y > 0.0 && y.is_finite() && x.is_finite()) {
                last = None;
                continue;
            }
            let p = to_px(x, y);
            if let Some(q) = last {
                segment(&mut img, q, p, s.width, s.colour, frame);
            }
            if few {
                brush(&mut img, p, s.width + 4, s.colour, frame);
            }
            last = Some(p);
        }
    }

    // Legend.
    if legend_w > 0 {
        let row = line + 12;
        let lx = frame.right + 20;
        let lh = pad + row * chart.series.len() as i64 + pad - 12;
        let rect = Frame {
            left: lx,
            top: frame.top,
            right: lx + legend_w,
            bottom: frame.top + lh,
        };
        rectangle(&mut img, rect, INK);
        for (k, s) in chart.series.iter().enumerate() {
            let y = frame.top + pad + row * k as i64 + line / 2;
            let whole = Frame {
                left: 0,
                top: 0,
                right: i64::from(w),
                bottom: i64::from(h),
            };
            let (a, b) = ((lx + pad) as f64, (lx + pad + swatch) as f64);
            segment(
                &mut img,
                (a, y as f64),
                (b, y as f64),
                s.width,
                s.colour,
                whole,
            );
            if few {
                brush(
                    &mut img,
                    ((a + b) / 2.0, y as f64),
                    s.width + 4,
                    s.colour,
                    whole,
                );
            }
            label(
                &mut img,
                lx + pad + swatch + 8,
                y,
                &s.name,
                LABEL_SCALE,
                Align::Left,
            );
        }
    }
    img
}

/// A closed curve of a [`Scatter`] panel: the polygon through `points` (data coordinates;
/// the last back to the first), `width` pixels wide.
#[derive(Clone, Debug)]
pub struct Curve {
    /// Points in drawing order; non-finite ones are skipped.
    pub points: Vec<(f64, f64)>,
    /// Line colour.
    pub colour: Rgb<u8>,
    /// Line width, pixels.
    pub width: u32,
}

/// One panel of a scatter figure: points, closed curves and markers in data coordinates,
/// drawn on linear axes with the same scale on both (so that a circle stays round).
#[derive(Clone, Debug)]
pub struct Scatter<'a> {
    /// Title above the panel.
    pub title: &'a str,
    /// Label under the x axis.
    pub x_label: &'a str,
    /// Label beside the y axis (drawn bottom to top).
    pub y_label: &'a str,
    /// Points `(x, y, colour)`, drawn as dots 3 pixels wide; non-finite ones are skipped.
    pub points: &'a [(f64, f64, Rgb<u8>)],
    /// Closed curves, drawn over the points.
    pub curves: &'a [Curve],
    /// Markers `(x, y, colour)`, drawn as squares 9 pixels wide on top.
    pub markers: &'a [(f64, f64, Rgb<u8>)],
}

/// Draws `panel` into `area` of `img` (the whole panel: title, tick labels and axis labels
/// inside it). The view is the bounding square of everything drawn, widened by 5%.
pub fn scatter_panel(img: &mut RgbImage, area: Frame, panel: &Scatter) {
    let (_, line) = font::text_size("0", LABEL_SCALE);
    let line = i64::from(line);
    let title_h = i64::from(font::text_size("T", LABEL_SCALE).1);
    let tick_w = i64::from(font::text_size("-00.0", LABEL_SCALE).0);
    // The largest square that fits beside the labels.
    let room_w = area.right - area.left - (line + 12 + tick_w + 10) - 10;
    let room_h = area.bottom - area.top - (title_h + 16) - (12 + line + 12 + line + 8);
    let side = room_w.min(room_h).max(10);
    let left = area.left + line + 12 + tick_w + 10 + (room_w - side) / 2;
    let top = area.top + title_h + 16;
    let frame = Frame {
        left,
        top,
        right: left + side,
        bottom: top + side,
    };
    let everything = panel
        .points
        .iter()
        .map(|p| (p.0, p.1))
        .chain(panel.curves.iter().flat_map(|c| c.points.iter().copied()))
        .chain(panel.markers.iter().map(|m| (m.0, m.1)))
        .filter(|p| p.0.is_finite() && p.1.is_finite());
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for (x, y) in everything {
        (lo[0], hi[0]) = (lo[0].min(x), hi[0].max(x));
        (lo[1], hi[1]) = (lo[1].min(y), hi[1].max(y));
    }
    if !lo[0].is_finite() {
        (lo, hi) = ([-1.0; 2], [1.0; 2]);
    }
    let span = ((hi[0] - lo[0]).max(hi[1] - lo[1]) * 1.05).max(1e-9);
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let view_lo = [centre[0] - span / 2.0, centre[1] - span / 2.0];
    let scale = side as f64 / span;
    let to_px = |x: f64, y: f64| {
        (
            frame.left as f64 + (x - view_lo[0]) * scale,
            frame.bottom as f64 - (y - view_lo[1]) * scale,
        )
    };

    // Grid and ticks, the same on both axes.
    for axis in 0..2 {
        let (ticks, step) = nice_ticks(view_lo[axis], view_lo[axis] + span, 5, 0.0);
        for &t in &ticks {
            let text = format_tick(t, step);
            if axis == 0 {
                let x = to_px(t, view_lo[1]).0.round() as i64;
                vline(img, x, frame.top, frame.bottom, GRID);
                font::fill(img, x, frame.bottom, 1, 7, INK);
                let y = frame.bottom + 12 + line / 2;
                label(img, x, y, &text, LABEL_SCALE, Align::Centre);
            } else {
                let y = to_px(view_lo[0], t).1.round() as i64;
                hline(img, frame.left, frame.right, y, GRID);
                font::fill(img, frame.left - 7, y, 7, 1, INK);
                label(img, frame.left - 10, y, &text, LABEL_SCALE, Align::Right);
            }
        }
    }
    rectangle(img, frame, INK);
    let mid_x = (frame.left + frame.right) / 2;
    label(
        img,
        mid_x,
        area.top + title_h / 2 + 4,
        panel.title,
        LABEL_SCALE,
        Align::Centre,
    );
    let x_label_y = frame.bottom + 12 + line + 12 + line / 2;
    label(
        img,
        mid_x,
        x_label_y,
        panel.x_label,
        LABEL_SCALE,
        Align::Centre,
    );
    let (yl_w, _) = font::text_size(panel.y_label, LABEL_SCALE);
    font::draw_text(
        img,
        frame.left - 10 - tick_w - 12 - line,
        (frame.top + frame.bottom) / 2 - i64::from(yl_w) / 2,
        panel.y_label,
        LABEL_SCALE,
        INK,
        Direction::Up,
    );

    for &(x, y, colour) in panel.points {
        if x.is_finite() && y.is_finite() {
            brush(img, to_px(x, y), 3, colour, frame);
        }
    }
    for curve in panel.curves {
        let ok: Vec<(f64, f64)> = curve
            .points
            .iter()
            .filter(|p| p.0.is_finite() && p.1.is_finite())
            .map(|p| to_px(p.0, p.1))
            .collect();
        for (k, &a) in ok.iter().enumerate() {
            segment(
                img,
                a,
                ok[(k + 1) % ok.len()],
                curve.width,
                curve.colour,
                frame,
            );
        }
    }
    for &(x, y, colour) in panel.markers {
        if x.is_finite() && y.is_finite() {
            brush(img, to_px(x, y), 9, INK, frame);
            brush(img, to_px(x, y), 5, colour, frame);
        }
    }
}

/// The ellipse `{μ + L·u : ‖u‖ = k}` of a 2 × 2 covariance `[[a, b], [b, c]]` (its
/// Cholesky factor `L`): the `k`-standard-deviation contour of N(μ, Σ), as `n` points.
/// A covariance that is not positive definite gives no points.
pub fn ellipse(mean: (f64, f64), cov: [[f64; 2]; 2], k: f64, n: usize) -> Vec<(f64, f64)> {
    let [[a, b], [_, c]] = cov;
    let l11 = a.sqrt();
    let l21 = b / l11;
    let l22 = (c - l21 * l21).sqrt();
    if !(l11 > 0.0 && l22 > 0.0 && l21.is_finite()) {
        return Vec::new();
    }
    (0..n)
        .map(|i| {
            let t = std::f64::consts::TAU * i as f64 / n as f64;
            let (u, v) = (k * t.cos(), k * t.sin());
            (mean.0 + l11 * u, mean.1 + l21 * u + l22 * v)
        })
        .collect()
}

/// [`TITLE_SCALE`], or [`LABEL_SCALE`] when the title would not fit in `width` pixels.
fn fitting_scale(title: &str, width: u32) -> u32 {
    if font::text_size(title, TITLE_SCALE).0 <= width {
        TITLE_SCALE
    } else {
        LABEL_SCALE
    }
}

fn hline(img: &mut RgbImage, x0: i64, x1: i64, y: i64, colour: Rgb<u8>) {
    font::fill(img, x0, y, x1 - x0 + 1, 1, colour);
}

fn vline(img: &mut RgbImage, x: i64, y0: i64, y1: i64, colour: Rgb<u8>) {
    font::fill(img, x, y0, 1, y1 - y0 + 1, colour);
}

fn rectangle(img: &mut RgbImage, f: Frame, colour: Rgb<u8>) {
    hline(img, f.left, f.right, f.top, colour);
    hline(img, f.left, f.right, f.bottom, colour);
    vline(img, f.left, f.top, f.bottom, colour);
    vline(img, f.right, f.top, f.bottom, colour);
}

/// A square dab `width` pixels wide centred on `p`, clipped to `clip`.
fn brush(img: &mut RgbImage, p: (f64, f64), width: u32, colour: Rgb<u8>, clip: Frame) {
    let half = f64::from(width) / 2.0;
    let (x0, y0) = ((p.0 - half).round() as i64, (p.1 - half).round() as i64);
    for y in y0.max(clip.top)..(y0 + i64::from(width)).min(clip.bottom + 1) {
        for x in x0.max(clip.left)..(x0 + i64::from(width)).min(clip.right + 1) {
            if x >= 0 && y >= 0 && x < i64::from(img.width()) && y < i64::from(img.height()) {
                img.put_pixel(x as u32, y as u32, colour);
            }
        }
    }
}

/// A line `width` pixels thick from `a` to `b`: dabs one pixel apart along it.
fn segment(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), width: u32, c: Rgb<u8>, clip: Frame) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for t in 0..=steps {
        let f = t as f64 / steps as f64;
        brush(
            img,
            (a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1)),
            width,
            c,
            clip,
        );
    }
}

/// Where a colour bar is drawn and what it shows.
#[derive(Clone, Copy, Debug)]
pub struct ColourBar {
    /// Left edge, pixels.
    pub x: i64,
    /// Top edge, pixels.
    pub y: i64,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels (at least 2).
    pub height: u32,
    /// The value at the top; the bottom is 0.
    pub max: f64,
}

impl ColourBar {
    /// The image row that shows fraction `t` ∈ [0, 1] of the scale: the top row shows
    /// exactly 1, the bottom row exactly 0, and row `y + r` shows `1 − r / (height − 1)`.
    pub fn row(&self, t: f64) -> i64 {
        self.y + ((1.0 - t.clamp(0.0, 1.0)) * f64::from(self.height - 1)).round() as i64
    }

    /// Paints the bar with `map` (linear RGB, encoded as [`crate::picture::to_srgb8`] does
    /// for the mesh views), frames it, and writes tick values (1-2-5 steps from 0 to `max`)
    /// to its right.
    pub fn draw(&self, img: &mut RgbImage, map: impl Fn(f64) -> [f64; 3]) {
        let h = f64::from(self.height - 1);
        for r in 0..self.height {
            let colour = crate::picture::to_srgb8(map(1.0 - f64::from(r) / h));
            font::fill(
                img,
                self.x,
                self.y + i64::from(r),
                i64::from(self.width),
                1,
                colour,
            );
        }
        let right = self.x + i64::from(self.width);
        rectangle(
            img,
            Frame {
                left: self.x - 1,
                top: self.y - 1,
                right,
                bottom: self.y + i64::from(self.height),
            },
            INK,
        );
        let (ticks, step) = nice_ticks(0.0, self.max, 5, 0.0);
        for t in ticks {
            let y = self.row(t / self.max);
            font::fill(img, right, y, 7, 1, INK);
            label(
                img,
                right + 12,
                y,
                &format_tick(t, step),
                LABEL_SCALE,
                Align::Left,
            );
        }
    }
}

/// `picture` under a title and subtitle, with a colour bar from 0 to `max` (labelled `unit`
/// above it) on its right.
pub fn with_colour_bar(
    picture: &RgbImage,
    title: &str,
    subtitle: &str,
    max: f64,
    unit: &str,
    map: impl Fn(f64) -> [f64; 3],
) -> (RgbImage, ColourBar) {
    let title_scale = fitting_scale(title, picture.width() + 100);
    let (_, th) = font::text_size(title, title_scale);
    let (_, sh) = font::text_size(subtitle, LABEL_SCALE);
    let header = 16 + th + 10 + sh + 12;
    let tick_w = font::text_size(&format_tick(max, max), LABEL_SCALE).0 + 24;
    let side = 24 + 32 + 12 + tick_w.max(font::text_size(unit, LABEL_SCALE).0) + 20;
    let (w, h) = (picture.width() + side, picture.height() + header);
    let mut img = RgbImage::from_pixel(w, h, BACKGROUND);
    image::imageops::replace(&mut img, picture, 0, i64::from(header));
    let cx = i64::from(w) / 2;
    label(
        &mut img,
        cx,
        16 + i64::from(th) / 2,
        title,
        title_scale,
        Align::Centre,
    );
    label(
        &mut img,
        cx,
        i64::from(16 + th + 10 + sh / 2),
        subtitle,
        LABEL_SCALE,
        Align::Centre,
    );
    let bar = ColourBar {
        x: i64::from(picture.width()) + 24,
        y: i64::from(header) + 40,
        width: 32,
        height: picture.height().saturating_sub(80).max(2),
        max: max.max(1e-12),
    };
    label(&mut img, bar.x, bar.y - 22, unit, LABEL_SCALE, Align::Left);
    bar.draw(&mut img, map);
    (img, bar)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::picture::{heat, to_srgb8};

    /// Every point of `ellipse(μ, Σ, k)` lies at Mahalanobis distance k from μ, the points
    /// go once around it, and a covariance that is not positive definite draws nothing.
    #[test]
    fn series_colours_do_not_repeat() {
        let dist = |a: Rgb<u8>, b: Rgb<u8>| {
            (0..3)
                .map(|c| (f64::from(a.0[c]) - f64::from(b.0[c])).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let colours: Vec<Rgb<u8>> = (0..64).map(series_colour).collect();
        assert_eq!(&colours[..10], &PALETTE[..]);
        for i in 0..colours.len() {
            assert!(
                dist(colours[i], BACKGROUND) > 100.0,
                "series {i}: {:?} is too close to the page",
                colours[i]
            );
            for j in 0..i {
                let d = dist(colours[i], colours[j]);
                let floor = if i < 20 { 25.0 } else { 12.0 };
                assert!(
                    d >= floor,
                    "series {j} and {i}: {:?} and {:?} only {d:.1} apart",
                    colours[j],
                    colours[i]
                );
            }
        }
        // The conversion itself: pure red, green and blue, and a grey.
        assert_eq!(hsl_to_rgb(0.0, 1.0, 0.5), Rgb([255, 0, 0]));
        assert_eq!(hsl_to_rgb(1.0 / 3.0, 1.0, 0.5), Rgb([0, 255, 0]));
        assert_eq!(hsl_to_rgb(2.0 / 3.0, 1.0, 0.5), Rgb([0, 0, 255]));
        assert_eq!(hsl_to_rgb(0.3, 0.0, 0.5), Rgb([128, 128, 128]));
    }

    #[test]
    fn ellipse_points_lie_on_the_k_sigma_contour() {
        let mut seed = 0x2545_f491_4f6c_dd1du64;
        let mut uniform = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..200 {
            let (a, b, c) = (
                0.01 + 4.0 * uniform(),
                2.0 * uniform() - 1.0,
                0.01 + 4.0 * uniform(),
            );
            // Σ = A Aᵀ with A = [[a, 0], [b, c]]: positive definite.
            let cov = [[a * a, a * b], [a * b, b * b + c * c]];
            let det = cov[0][0] * cov[1][1] - cov[0][1] * cov[1][0];
            let mean = (10.0 * uniform() - 5.0, 10.0 * uniform() - 5.0);
            let k = 0.5 + 2.0 * uniform();
            let points = ellipse(mean, cov, k, 64);
            assert_eq!(points.len(), 64);
            let mut turn = 0.0;
            for (i, &(x, y)) in points.iter().enumerate() {
                let (dx, dy) = (x - mean.0, y - mean.1);
                let m2 =
                    (cov[1][1] * dx * dx - 2.0 * cov[0][1] * dx * dy + cov[0][0] * dy * dy) / det;
                assert!((m2.sqrt() - k).abs() < 1e-9 * k, "{m2} against {k}²");
                let (nx, ny) = points[(i + 1) % points.len()];
                let (ex, ey) = (nx - mean.0, ny - mean.1);
                turn += (dx * ey - dy * ex).atan2(dx * ex + dy * ey);
            }
            assert!((turn.abs() - std::f64::consts::TAU).abs() < 1e-9, "{turn}");
        }
        assert!(ellipse((0.0, 0.0), [[1.0, 2.0], [2.0, 1.0]], 1.0, 8).is_empty());
        assert!(ellipse((0.0, 0.0), [[0.0, 0.0], [0.0, 1.0]], 1.0, 8).is_empty());
        assert!(ellipse((0.0, 0.0), [[f64::NAN, 0.0], [0.0, 1.0]], 1.0, 8).is_empty());
    }

    /// A scatter panel draws its points, curves and markers where the equal-scale view
    /// puts them, inside its frame, and nothing outside its area.
    #[test]
    fn scatter_panel_draws_inside_its_area() {
        let mut img = RgbImage::from_pixel(500, 500, BACKGROUND);
        let red = Rgb([200, 0, 0]);
        let blue = Rgb([0, 0, 200]);
        let green = Rgb([0, 150, 0]);
        let points = [(0.0, 0.0, red), (4.0, 4.0, red)];
        let curves = [Curve {
            points: ellipse((2.0, 2.0), [[1.0, 0.0], [0.0, 1.0]], 1.0, 64),
            colour: blue,
            width: 2,
        }];
        let markers = [(2.0, 2.0, green)];
        let area = Frame {
            left: 50,
            top: 20,
            right: 450,
            bottom: 480,
        };
        let panel = Scatter {
            title: "t",
            x_label: "x",
            y_label: "y",
            points: &points,
            curves: &curves,
            markers: &markers,
        };
        scatter_panel(&mut img, area, &panel);
        let count = |c: Rgb<u8>| img.pixels().filter(|p| **p == c).count();
        assert!(count(red) >= 2 * 4, "two dots");
        assert!(count(blue) > 64, "the circle");
        assert!(count(green) >= 9, "the marker");
        for (x, y, p) in img.enumerate_pixels() {
            let inside = (50..=450).contains(&i64::from(x)) && (20..=480).contains(&i64::from(y));
            assert!(
                inside || *p == BACKGROUND,
                "drawn at ({x}, {y}), outside the area"
            );
        }
        // The circle is round: as wide as it is tall, in pixels.
        let blues: Vec<(u32, u32)> = img
            .enumerate_pixels()
            .filter(|(_, _, p)| **p == blue)
            .map(|(x, y, _)| (x, y))
            .collect();
        let span = |f: fn(&(u32, u32)) -> u32| {
            let v: Vec<u32> = blues.iter().map(f).collect();
            v.iter().max().unwrap() - v.iter().min().unwrap()
        };
        assert!(span(|p| p.0).abs_diff(span(|p| p.1)) <= 1);
    }

    #[test]
    fn colour_bar_pixel_at_a_fraction_is_the_colour_map_there() {
        let picture = RgbImage::from_pixel(300, 281, BACKGROUND);
        let (img, bar) = with_colour_bar(&picture, "title", "subtitle", 2.5, "mm", heat);
        // height 201: the rows of t = 0, 1/4, 1/2, 3/4, 1 are exact (t · 200 is whole).
        assert_eq!(bar.height, 201);
        let x = (bar.x + i64::from(bar.width) / 2) as u32;
        for t in [0.0, 0.25, 0.5, 0.75, 1.0] {
            let got = *img.get_pixel(x, bar.row(t) as u32);
            assert_eq!(got, to_srgb8(heat(t)), "t = {t}");
        }
        // The ends differ, so an upside-down bar would fail.
        assert_ne!(to_srgb8(heat(0.25)), to_srgb8(heat(0.75)));
        assert_eq!(bar.row(1.0), bar.y);
        assert_eq!(bar.row(0.0), bar.y + 200);
    }

    #[test]
    fn colour_bar_ticks_are_labelled() {
        let mut img = RgbImage::from_pixel(200, 260, BACKGROUND);
        let bar = ColourBar {
            x: 10,
            y: 20,
            width: 20,
            height: 201,
            max: 2.0,
        };
        bar.draw(&mut img, heat);
        // Ticks at 0, 0.5, 1, 1.5, 2: ink right of the tick marks at each of those rows.
        for t in [0.0, 0.25, 0.5, 0.75, 1.0] {
            let y = bar.row(t);
            let ink = (y - 7..=y + 7)
                .flat_map(|yy| (42..80).map(move |xx| (xx as u32, yy as u32)))
                .filter(|&(xx, yy)| *img.get_pixel(xx, yy) != BACKGROUND)
                .count();
            assert!(ink > 10, "no label at t = {t}");
        }
    }

    #[test]
    fn ticks_are_nice_and_formatted() {
        assert_eq!(
            nice_ticks(0.0, 9.0, 8, 1.0),
            (vec![0., 2., 4., 6., 8.], 2.0)
        );
        assert_eq!(nice_ticks(0.0, 1.0, 8, 1.0), (vec![0., 1.], 1.0));
        assert_eq!(nice_ticks(0.0, 0.93, 5, 0.0).1, 0.2);
        assert_eq!(format_tick(0.6000000000000001, 0.2), "0.6");
        assert_eq!(format_tick(40.0, 20.0), "40");
        assert_eq!(format_tick(-0.0, 0.5), "0.0");
        let (plain, exponent) = (PowerStyle::Plain, PowerStyle::Exponent);
        assert_eq!(format_power(1, -7, exponent), "1e-7");
        assert_eq!(format_power(1, 0, exponent), "1e0");
        assert_eq!(format_power(1, 0, plain), "1");
        assert_eq!(format_power(5, -2, plain), "0.05");
        assert_eq!(format_power(2, 3, plain), "2000");
        assert_eq!(PowerStyle::for_decades(-2, 3), plain);
        assert_eq!(PowerStyle::for_decades(-3, 0), exponent);
        assert_eq!(
            decade_range([3e-7, 0.0, 0.9, -1.0].into_iter()),
            Some((-7, 0))
        );
        assert_eq!(decade_range([1.0].into_iter()), Some((0, 1)));
        assert_eq!(decade_range([0.0].into_iter()), None);
    }

    #[test]
    fn chart_draws_lines_labels_and_legend() {
        let series = vec![
            Series {
                name: "total".into(),
                colour: INK,
                width: 4,
                points: (0..20)
                    .map(|i| (i as f64, 2.0 / (1.0 + i as f64)))
                    .collect(),
            },
            Series {
                name: "vertex".into(),
                colour: PALETTE[0],
                width: 2,
                points: (0..20)
                    .map(|i| (i as f64, 1e-4 * (1.0 + i as f64)))
                    .collect(),
            },
        ];
        let img = log_line_chart(&LogChart {
            title: "Training loss",
            x_label: "iteration",
            y_label: "loss",
            series: &series,
            size: (900, 600),
            min_x_step: 1.0,
        });
        assert_eq!(img.dimensions(), (900, 600));
        let count = |c: Rgb<u8>| img.pixels().filter(|p| **p == c).count();
        assert!(count(PALETTE[0]) > 500, "the vertex line is missing");
        // Title band: ink in the top 45 rows.
        let title_ink = (0..45)
            .flat_map(|y| (0..900).map(move |x| (x, y)))
            .filter(|&(x, y)| *img.get_pixel(x, y) == INK)
            .count();
        assert!(title_ink > 100, "title missing ({title_ink} pixels)");
    }
}
