//! Charts for run reports, drawn with the built-in [`font`]: a line chart with
//! a logarithmic y axis (decade ticks), a linear x axis (1-2-5 ticks), axis labels, a title
//! and a legend ([`log_line_chart`]), and a figure that puts a vertical colour bar with
//! labelled ticks beside a picture ([`with_colour_bar`]).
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
