//! A built-in 5×7 bitmap font for the labels of report pictures (tick values, axis labels,
//! titles, legends), so that the pictures need no font file or text-rendering dependency.
//!
//! Each glyph is 5 columns by 7 rows down to the baseline, plus 2 rows below it for the
//! descenders of g, j, p, q and y, in a cell [`ADVANCE`] × [`LINE_HEIGHT`] (6 × 9) pixels at
//! scale 1; at scale `s` every font pixel becomes an `s × s` square. The set covers ASCII
//! letters, digits, space and `. , ; - + % ( ) / : _ = < >`; any other character is drawn as
//! a hollow box, so a missing glyph shows instead of vanishing.

use image::{Rgb, RgbImage};

/// Glyph width in font pixels.
pub const GLYPH_WIDTH: u32 = 5;
/// Glyph height in font pixels: 7 rows down to the baseline, then 2 for descenders
/// (g, j, p, q, y).
pub const GLYPH_HEIGHT: u32 = 9;
/// Horizontal distance between the left edges of two characters, in font pixels (one
/// column of spacing).
pub const ADVANCE: u32 = 6;
/// Height of a line of text in font pixels (the glyph cell; spacing between lines is left
/// to the caller).
pub const LINE_HEIGHT: u32 = GLYPH_HEIGHT;

/// The [`GLYPH_HEIGHT`] rows of `c`, top first, bit 4 = leftmost column; `None` when the
/// font has no glyph for it.
#[rustfmt::skip]
pub fn glyph(c: char) -> Option<[u8; 9]> {
    // Letters with descenders use the two rows under the baseline.
    let tall = match c {
        'g' => [0, 0, 0b01111, 0b10001, 0b10001, 0b10001, 0b01111, 0b00001, 0b01110],
        'j' => [0b00010, 0, 0b00110, 0b00010, 0b00010, 0b00010, 0b00010, 0b10010, 0b01100],
        'p' => [0, 0, 0b11110, 0b10001, 0b10001, 0b10001, 0b11110, 0b10000, 0b10000],
        'q' => [0, 0, 0b01111, 0b10001, 0b10001, 0b10001, 0b01111, 0b00001, 0b00001],
        'y' => [0, 0, 0b10001, 0b10001, 0b10001, 0b10001, 0b01111, 0b00001, 0b01110],
        _ => return base(c).map(|r| [r[0], r[1], r[2], r[3], r[4], r[5], r[6], 0, 0]),
    };
    Some(tall)
}

/// Glyphs that sit on the baseline: 7 rows, the last on the baseline.
#[rustfmt::skip]
fn base(c: char) -> Option<[u8; 7]> {
    Some(match c {
        ' ' => [0; 7],
        '0' => [0b01110, 0b10001, 0b10011, 0b10101, 0b11001, 0b10001, 0b01110],
        '1' => [0b00100, 0b01100, 0b00100, 0b00100, 0b00100, 0b00100, 0b01110],
        '2' => [0b01110, 0b10001, 0b00001, 0b00010, 0b00100, 0b01000, 0b11111],
        '3' => [0b11111, 0b00010, 0b00100, 0b00010, 0b00001, 0b10001, 0b01110],
        '4' => [0b00010, 0b00110, 0b01010, 0b10010, 0b11111, 0b00010, 0b00010],
        '5' => [0b11111, 0b10000, 0b11110, 0b00001, 0b00001, 0b10001, 0b01110],
        '6' => [0b00110, 0b01000, 0b10000, 0b11110, 0b10001, 0b10001, 0b01110],
        '7' => [0b11111, 0b00001, 0b00010, 0b00100, 0b01000, 0b01000, 0b01000],
        '8' => [0b01110, 0b10001, 0b10001, 0b01110, 0b10001, 0b10001, 0b01110],
        '9' => [0b01110, 0b10001, 0b10001, 0b01111, 0b00001, 0b00010, 0b01100],
        'A' => [0b01110, 0b10001, 0b10001, 0b10001, 0b11111, 0b10001, 0b10001],
        'B' => [0b11110, 0b10001, 0b10001, 0b11110, 0b10001, 0b10001, 0b11110],
        'C' => [0b01110, 0b10001, 0b10000, 0b10000, 0b10000, 0b10001, 0b01110],
        'D' => [0b11100, 0b10010, 0b10001, 0b10001, 0b10001, 0b10010, 0b11100],
        'E' => [0b11111, 0b10000, 0b10000, 0b11110, 0b10000, 0b10000, 0b11111],
        'F' => [0b11111, 0b10000, 0b10000, 0b11110, 0b10000, 0b10000, 0b10000],
        'G' => [0b01110, 0b10001, 0b10000, 0b10111, 0b10001, 0b10001, 0b01111],
        'H' => [0b10001, 0b10001, 0b10001, 0b11111, 0b10001, 0b10001, 0b10001],
        'I' => [0b01110, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b01110],
        'J' => [0b00111, 0b00010, 0b00010, 0b00010, 0b00010, 0b10010, 0b01100],
        'K' => [0b10001, 0b10010, 0b10100, 0b11000, 0b10100, 0b10010, 0b10001],
        'L' => [0b10000, 0b10000, 0b10000, 0b10000, 0b10000, 0b10000, 0b11111],
        'M' => [0b10001, 0b11011, 0b10101, 0b10101, 0b10001, 0b10001, 0b10001],
        'N' => [0b10001, 0b10001, 0b11001, 0b10101, 0b10011, 0b10001, 0b10001],
        'O' => [0b01110, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01110],
        'P' => [0b11110, 0b10001, 0b10001, 0b11110, 0b10000, 0b10000, 0b10000],
        'Q' => [0b01110, 0b10001, 0b10001, 0b10001, 0b10101, 0b10010, 0b01101],
        'R' => [0b11110, 0b10001, 0b10001, 0b11110, 0b10100, 0b10010, 0b10001],
        'S' => [0b01111, 0b10000, 0b10000, 0b01110, 0b00001, 0b00001, 0b11110],
        'T' => [0b11111, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100],
        'U' => [0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01110],
        'V' => [0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b01010, 0b00100],
        'W' => [0b10001, 0b10001, 0b10001, 0b10101, 0b10101, 0b10101, 0b01010],
        'X' => [0b10001, 0b10001, 0b01010, 0b00100, 0b01010, 0b10001, 0b10001],
        'Y' => [0b10001, 0b10001, 0b10001, 0b01010, 0b00100, 0b00100, 0b00100],
        'Z' => [0b11111, 0b00001, 0b00010, 0b00100, 0b01000, 0b10000, 0b11111],
        'a' => [0b00000, 0b00000, 0b01110, 0b00001, 0b01111, 0b10001, 0b01111],
        'b' => [0b10000, 0b10000, 0b10110, 0b11001, 0b10001, 0b10001, 0b11110],
        'c' => [0b00000, 0b00000, 0b01110, 0b10000, 0b10000, 0b10001, 0b01110],
        'd' => [0b00001, 0b00001, 0b01101, 0b10011, 0b10001, 0b10001, 0b01111],
        'e' => [0b00000, 0b00000, 0b01110, 0b10001, 0b11111, 0b10000, 0b01110],
        'f' => [0b00110, 0b01001, 0b01000, 0b11100, 0b01000, 0b01000, 0b01000],
        'h' => [0b10000, 0b10000, 0b10110, 0b11001, 0b10001, 0b10001, 0b10001],
        'i' => [0b00100, 0b00000, 0b01100, 0b00100, 0b00100, 0b00100, 0b01110],
        'k' => [0b10000, 0b10000, 0b10010, 0b10100, 0b11000, 0b10100, 0b10010],
        'l' => [0b01100, 0b00100, 0b00100, 0b00100, 0b00100, 0b00100, 0b01110],
        'm' => [0b00000, 0b00000, 0b11010, 0b10101, 0b10101, 0b10001, 0b10001],
        'n' => [0b00000, 0b00000, 0b10110, 0b11001, 0b10001, 0b10001, 0b10001],
        'o' => [0b00000, 0b00000, 0b01110, 0b10001, 0b10001, 0b10001, 0b01110],
        'r' => [0b00000, 0b00000, 0b10110, 0b11001, 0b10000, 0b10000, 0b10000],
        's' => [0b00000, 0b00000, 0b01110, 0b10000, 0b01110, 0b00001, 0b11110],
        't' => [0b01000, 0b01000, 0b11100, 0b01000, 0b01000, 0b01001, 0b00110],
        'u' => [0b00000, 0b00000, 0b10001, 0b10001, 0b10001, 0b10011, 0b01101],
        'v' => [0b00000, 0b00000, 0b10001, 0b10001, 0b10001, 0b01010, 0b00100],
        'w' => [0b00000, 0b00000, 0b10001, 0b10001, 0b10101, 0b10101, 0b01010],
        'x' => [0b00000, 0b00000, 0b10001, 0b01010, 0b00100, 0b01010, 0b10001],
        'z' => [0b00000, 0b00000, 0b11111, 0b00010, 0b00100, 0b01000, 0b11111],
        '.' => [0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b01100, 0b01100],
        ',' => [0b00000, 0b00000, 0b00000, 0b00000, 0b01100, 0b00100, 0b01000],
        '-' => [0b00000, 0b00000, 0b00000, 0b11111, 0b00000, 0b00000, 0b00000],
        '+' => [0b00000, 0b00100, 0b00100, 0b11111, 0b00100, 0b00100, 0b00000],
        '%' => [0b11000, 0b11001, 0b00010, 0b00100, 0b01000, 0b10011, 0b00011],
        '(' => [0b00010, 0b00100, 0b01000, 0b01000, 0b01000, 0b00100, 0b00010],
        ')' => [0b01000, 0b00100, 0b00010, 0b00010, 0b00010, 0b00100, 0b01000],
        '/' => [0b00000, 0b00001, 0b00010, 0b00100, 0b01000, 0b10000, 0b00000],
        ':' => [0b00000, 0b01100, 0b01100, 0b00000, 0b01100, 0b01100, 0b00000],
        ';' => [0b00000, 0b01100, 0b01100, 0b00000, 0b01100, 0b00100, 0b01000],
        '_' => [0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b00000, 0b11111],
        '=' => [0b00000, 0b00000, 0b11111, 0b00000, 0b11111, 0b00000, 0b00000],
        '<' => [0b00010, 0b00100, 0b01000, 0b10000, 0b01000, 0b00100, 0b00010],
        '>' => [0b01000, 0b00100, 0b00010, 0b00001, 0b00010, 0b00100, 0b01000],
        _ => return None,
    })
}

/// The hollow box drawn for a character the font lacks.
#[rustfmt::skip]
const MISSING: [u8; 9] = [0b11111, 0b10001, 0b10001, 0b10001, 0b10001, 0b10001, 0b11111, 0, 0];

/// Width and height in pixels of `text` drawn at `scale` on one line (the last character's
/// spacing column is not counted).
pub fn text_size(text: &str, scale: u32) -> (u32, u32) {
    let n = text.chars().count() as u32;
    let width = if n == 0 {
        0
    } else {
        (n * ADVANCE - (ADVANCE - GLYPH_WIDTH)) * scale
    };
    (width, LINE_HEIGHT * scale)
}

/// Which way text runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    /// Left to right, upright.
    Right,
    /// Bottom to top, turned 90° anticlockwise (a y-axis label); its bounding box is
    /// [`text_size`] with width and height swapped.
    Up,
}

/// Draws `text` with the top-left corner of its bounding box at (`x`, `y`), each font pixel
/// an `scale × scale` square of `colour`. Pixels outside the image are skipped.
pub fn draw_text(
    img: &mut RgbImage,
    x: i64,
    y: i64,
    text: &str,
    scale: u32,
    colour: Rgb<u8>,
    direction: Direction,
) {
    let s = i64::from(scale);
    let width = i64::from(text_size(text, scale).0);
    for (k, c) in text.chars().enumerate() {
        let rows = glyph(c).unwrap_or(MISSING);
        let offset = k as i64 * i64::from(ADVANCE) * s;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..GLYPH_WIDTH {
                if bits >> (GLYPH_WIDTH - 1 - col) & 1 == 0 {
                    continue;
                }
                // Font pixel (col, r) of character k, in upright text coordinates.
                let (u, v) = (offset + i64::from(col) * s, r as i64 * s);
                let (px, py) = match direction {
                    Direction::Right => (x + u, y + v),
                    // Turned anticlockwise: text x runs up the image, text y runs right.
                    Direction::Up => (x + v, y + width - u - s),
                };
                fill(img, px, py, s, s, colour);
            }
        }
    }
}

/// Fills the `w × h` rectangle at (`x`, `y`) with `colour`, clipped to the image.
pub fn fill(img: &mut RgbImage, x: i64, y: i64, w: i64, h: i64, colour: Rgb<u8>) {
    let (iw, ih) = (i64::from(img.width()), i64::from(img.height()));
    for yy in y.max(0)..(y + h).min(ih) {
        for xx in x.max(0)..(x + w).min(iw) {
            img.put_pixel(xx as u32, yy as u32, colour);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const WHITE: Rgb<u8> = Rgb([255, 255, 255]);
    const BLACK: Rgb<u8> = Rgb([0, 0, 0]);

    fn inked(img: &RgbImage) -> Vec<(u32, u32)> {
        img.enumerate_pixels()
            .filter(|(_, _, p)| **p != WHITE)
            .map(|(x, y, _)| (x, y))
            .collect()
    }

    #[test]
    fn text_is_drawn_inside_its_box_and_only_there() {
        let mut img = RgbImage::from_pixel(300, 60, WHITE);
        let text = "log loss 1e-3 (mm)";
        let (w, h) = text_size(text, 2);
        // 18 characters: 17 advances of 6 plus a 5-wide glyph, doubled; 9 rows doubled.
        assert_eq!((w, h), ((17 * 6 + 5) * 2, 18));
        draw_text(&mut img, 10, 20, text, 2, BLACK, Direction::Right);
        let ink = inked(&img);
        assert!(ink.len() > 100, "only {} pixels inked", ink.len());
        for &(x, y) in &ink {
            assert!(
                (10..10 + w).contains(&x) && (20..20 + h).contains(&y),
                "({x}, {y})"
            );
        }
        // Ink reaches both ends of the box ('l' starts in column 1, ')' ends in column 3) and
        // the descender rows (the tail of 'g').
        assert!(ink.iter().any(|&(x, _)| x < 10 + 2 * ADVANCE));
        assert!(ink.iter().any(|&(x, _)| x >= 10 + w - 2 * ADVANCE));
        assert!(ink.iter().any(|&(_, y)| y >= 20 + 7 * 2));
    }

    #[test]
    fn glyphs_are_distinct_and_unknown_characters_show_a_box() {
        let chars: Vec<char> = ('0'..='9')
            .chain('a'..='z')
            .chain('A'..='Z')
            .chain(".,;-+%()/:_=<>".chars())
            .collect();
        for (i, a) in chars.iter().enumerate() {
            let ga = glyph(*a).unwrap_or_else(|| panic!("no glyph for {a:?}"));
            assert!(ga.iter().any(|r| *r != 0), "{a:?} is blank");
            assert!(ga.iter().all(|r| *r < 32), "{a:?} wider than 5");
            for b in &chars[i + 1..] {
                // 'O' and '0' differ by the slash; 'l' and 'I' by the top serif.
                assert_ne!(Some(ga), glyph(*b), "{a:?} and {b:?} look the same");
            }
        }
        assert_eq!(glyph('µ'), None);
        let mut img = RgbImage::from_pixel(10, 10, WHITE);
        draw_text(&mut img, 0, 0, "µ", 1, BLACK, Direction::Right);
        assert_eq!(inked(&img).len(), 5 + 5 + 2 * 5, "hollow 5×7 box");
    }

    #[test]
    fn upward_text_is_the_upright_text_turned_anticlockwise() {
        let text = "loss";
        let (w, h) = text_size(text, 1);
        let mut right = RgbImage::from_pixel(w, h, WHITE);
        draw_text(&mut right, 0, 0, text, 1, BLACK, Direction::Right);
        let mut up = RgbImage::from_pixel(h, w, WHITE);
        draw_text(&mut up, 0, 0, text, 1, BLACK, Direction::Up);
        // Anticlockwise: upright pixel (u, v) lands at (v, w - 1 - u).
        for (u, v, p) in right.enumerate_pixels() {
            assert_eq!(p, up.get_pixel(v, w - 1 - u), "({u}, {v})");
        }
        assert!(!inked(&up).is_empty());
    }
}
