//! The picture strip's labels: each tile names its frame and, for retrievals, how far it
//! lies from the query, in a 3 x 5 pixel font drawn into the image (no font files).

/// The three tiles of one strip row: the query, its top-1 retrieval, and the database
/// frame nearest to the query by position (the right answer).
#[derive(Debug, Clone, PartialEq)]
pub struct StripRow {
    pub query_frame: i64,
    pub top1_frame: i64,
    /// Ground-plane distance from the query's position (m).
    pub top1_m: f64,
    pub nearest_frame: i64,
    pub nearest_m: f64,
}

impl StripRow {
    /// The tiles' labels, left to right, frame numbers first: `q 12`, `top-1 40 3.2m`,
    /// `gt 13 0.4m`.
    pub fn labels(&self) -> [String; 3] {
        [
            format!("q {}", self.query_frame),
            format!("top-1 {} {:.1}m", self.top1_frame, self.top1_m),
            format!("gt {} {:.1}m", self.nearest_frame, self.nearest_m),
        ]
    }
}

/// Glyph rows, 3 bits each (MSB left), for the characters labels use.
fn glyph(c: char) -> Option<[u8; 5]> {
    Some(match c {
        '0' => [0b111, 0b101, 0b101, 0b101, 0b111],
        '1' => [0b010, 0b110, 0b010, 0b010, 0b111],
        '2' => [0b111, 0b001, 0b111, 0b100, 0b111],
        '3' => [0b111, 0b001, 0b111, 0b001, 0b111],
        '4' => [0b101, 0b101, 0b111, 0b001, 0b001],
        '5' => [0b111, 0b100, 0b111, 0b001, 0b111],
        '6' => [0b111, 0b100, 0b111, 0b101, 0b111],
        '7' => [0b111, 0b001, 0b010, 0b010, 0b010],
        '8' => [0b111, 0b101, 0b111, 0b101, 0b111],
        '9' => [0b111, 0b101, 0b111, 0b001, 0b111],
        '.' => [0b000, 0b000, 0b000, 0b000, 0b010],
        '-' => [0b000, 0b000, 0b111, 0b000, 0b000],
        'm' => [0b000, 0b000, 0b111, 0b111, 0b101],
        'q' => [0b000, 0b111, 0b101, 0b111, 0b001],
        't' => [0b010, 0b111, 0b010, 0b010, 0b011],
        'o' => [0b000, 0b000, 0b111, 0b101, 0b111],
        'p' => [0b000, 0b111, 0b101, 0b111, 0b100],
        'g' => [0b000, 0b111, 0b101, 0b111, 0b011],
        ' ' => [0; 5],
        _ => return None,
    })
}

/// Height of a line of text drawn at `scale` (pixels).
pub fn text_height(scale: u32) -> u32 {
    5 * scale
}

/// The pixels (x, y) that `text` lights when drawn at (0, 0), each glyph 3 x 5 cells of
/// `scale` pixels with one cell between glyphs; characters without a glyph are a gap.
pub fn text_pixels(text: &str, scale: u32) -> Vec<(u32, u32)> {
    let mut lit = Vec::new();
    for (i, c) in text.chars().enumerate() {
        let Some(rows) = glyph(c) else { continue };
        let x0 = i as u32 * 4 * scale;
        for (r, bits) in rows.iter().enumerate() {
            for col in 0..3u32 {
                if bits >> (2 - col) & 1 == 1 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            lit.push((x0 + col * scale + dx, r as u32 * scale + dy));
                        }
                    }
                }
            }
        }
    }
    lit
}

/// Draw `text` with its top left at (`x`, `y`), clipped to the canvas.
pub fn draw_text(canvas: &mut image::RgbImage, x: u32, y: u32, text: &str, scale: u32) {
    let (w, h) = canvas.dimensions();
    for (dx, dy) in text_pixels(text, scale) {
        if x + dx < w && y + dy < h {
            canvas.put_pixel(x + dx, y + dy, image::Rgb([0, 0, 0]));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_name_frames_and_distances() {
        let row = StripRow {
            query_frame: 12,
            top1_frame: 40,
            top1_m: 23.25,
            nearest_frame: 13,
            nearest_m: 0.44,
        };
        assert_eq!(row.labels(), ["q 12", "top-1 40 23.2m", "gt 13 0.4m"]);
        // Every character a label can hold has a glyph.
        for label in row.labels() {
            assert!(label.chars().all(|c| glyph(c).is_some()), "{label}");
        }
    }

    #[test]
    fn text_is_drawn_glyph_by_glyph() {
        // "1" at scale 1: the 3 x 5 rows 010 110 010 010 111.
        let mut one = text_pixels("1", 1);
        one.sort();
        let want = vec![
            (0, 1),
            (0, 4),
            (1, 0),
            (1, 1),
            (1, 2),
            (1, 3),
            (1, 4),
            (2, 4),
        ];
        assert_eq!(one, want);
        // A second glyph starts 4 cells on; scale 2 makes each cell 2 x 2 pixels.
        let pair = text_pixels("11", 1);
        assert_eq!(pair.len(), 16);
        assert!(pair.contains(&(5, 0)) && !pair.contains(&(3, 0)));
        assert_eq!(text_pixels("1", 2).len(), 8 * 4);
        assert_eq!(text_height(2), 10);
        // An unknown character is a gap, not a panic.
        assert_eq!(text_pixels("?", 1), vec![]);
    }
}
