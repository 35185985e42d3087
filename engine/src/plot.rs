//! A small 2-D scene description (lines, polylines, rectangles, circles,
//! text; opaque RGB colours) and its two renderings: SVG text, and a
//! rasterized image that [`png`] writes as a PNG file. The benchmark figures
//! ([`crate::figures`]) are built once as a [`Scene`] and rendered both
//! ways, so the SVG and the PNG show the same thing.
//!
//! Coordinates are pixels, origin at the top left, y down; a 1-pixel line
//! at `x + 0.5` covers exactly column `x`. The rasterizer antialiases by
//! coverage (the area of each pixel a rectangle covers; the distance of its
//! centre from a line or circle), quantized to eighths so that a plot keeps
//! few distinct colours. Lines have butt caps; a polyline's joints are
//! rounded. Text is the built-in 5x7 bitmap font ([`font`]) at a whole-number
//! scale, its origin on the baseline; in SVG it is set in a monospace font
//! of the same advance (6 px per unit of scale, font size 10 px).

pub mod font;
pub mod png;

use std::fmt::Write;

/// An opaque colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Color(pub u8, pub u8, pub u8);

impl Color {
    pub const WHITE: Color = Color(255, 255, 255);
    pub const BLACK: Color = Color(0, 0, 0);

    /// `#rrggbb`.
    pub fn hex(self) -> String {
        format!("#{:02x}{:02x}{:02x}", self.0, self.1, self.2)
    }

    /// `self` over `under` at opacity `alpha` (0..=1).
    fn over(self, under: [u8; 3], alpha: f32) -> [u8; 3] {
        let mix = |a: u8, b: u8| (a as f32 * alpha + b as f32 * (1.0 - alpha)).round() as u8;
        [
            mix(self.0, under[0]),
            mix(self.1, under[1]),
            mix(self.2, under[2]),
        ]
    }
}

/// Where a text's origin sits along it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Anchor {
    Start,
    Middle,
    End,
}

/// An outline: colour and width in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stroke {
    pub color: Color,
    pub width: f32,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// A straight line; `dash` is `(on, off)` lengths in pixels.
    Line {
        from: (f32, f32),
        to: (f32, f32),
        stroke: Stroke,
        dash: Option<(f32, f32)>,
    },
    /// Connected segments with rounded joints.
    Polyline {
        points: Vec<(f32, f32)>,
        stroke: Stroke,
        dash: Option<(f32, f32)>,
    },
    Rect {
        x: f32,
        y: f32,
        w: f32,
        h: f32,
        fill: Option<Color>,
        stroke: Option<Stroke>,
    },
    Circle {
        center: (f32, f32),
        r: f32,
        fill: Option<Color>,
        stroke: Option<Stroke>,
    },
    /// Text with its origin on the baseline; `vertical` turns it a quarter
    /// turn counterclockwise about the origin (reading upwards).
    Text {
        at: (f32, f32),
        text: String,
        scale: u32,
        color: Color,
        anchor: Anchor,
        vertical: bool,
    },
}

/// Shapes drawn in order over a background.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub width: u32,
    pub height: u32,
    pub background: Color,
    pub shapes: Vec<Shape>,
}

impl Scene {
    pub fn new(width: u32, height: u32) -> Scene {
        Scene {
            width,
            height,
            background: Color::WHITE,
            shapes: Vec::new(),
        }
    }

    pub fn line(&mut self, from: (f32, f32), to: (f32, f32), color: Color, width: f32) {
        self.shapes.push(Shape::Line {
            from,
            to,
            stroke: Stroke { color, width },
            dash: None,
        });
    }

    pub fn dashed(
        &mut self,
        from: (f32, f32),
        to: (f32, f32),
        color: Color,
        width: f32,
        dash: (f32, f32),
    ) {
        self.shapes.push(Shape::Line {
            from,
            to,
            stroke: Stroke { color, width },
            dash: Some(dash),
        });
    }

    pub fn polyline(
        &mut self,
        points: Vec<(f32, f32)>,
        color: Color,
        width: f32,
        dash: Option<(f32, f32)>,
    ) {
        self.shapes.push(Shape::Polyline {
            points,
            stroke: Stroke { color, width },
            dash,
        });
    }

    pub fn fill_rect(&mut self, x: f32, y: f32, w: f32, h: f32, color: Color) {
        self.shapes.push(Shape::Rect {
            x,
            y,
            w,
            h,
            fill: Some(color),
            stroke: None,
        });
    }

    pub fn rect(
        &mut self,
        (x, y, w, h): (f32, f32, f32, f32),
        fill: Option<Color>,
        stroke: Option<Stroke>,
    ) {
        self.shapes.push(Shape::Rect {
            x,
            y,
            w,
            h,
            fill,
            stroke,
        });
    }

    pub fn circle(
        &mut self,
        center: (f32, f32),
        r: f32,
        fill: Option<Color>,
        stroke: Option<Stroke>,
    ) {
        self.shapes.push(Shape::Circle {
            center,
            r,
            fill,
            stroke,
        });
    }

    pub fn text(&mut self, at: (f32, f32), text: &str, scale: u32, color: Color, anchor: Anchor) {
        self.shapes.push(Shape::Text {
            at,
            text: text.into(),
            scale,
            color,
            anchor,
            vertical: false,
        });
    }

    pub fn vertical_text(&mut self, at: (f32, f32), text: &str, scale: u32, color: Color) {
        self.shapes.push(Shape::Text {
            at,
            text: text.into(),
            scale,
            color,
            anchor: Anchor::Middle,
            vertical: true,
        });
    }

    /// The scene as a standalone SVG document.
    pub fn to_svg(&self) -> String {
        let mut s = String::new();
        let (w, h) = (self.width, self.height);
        let _ = writeln!(
            s,
            r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}">"#
        );
        let _ = writeln!(
            s,
            r#"<rect x="0" y="0" width="{w}" height="{h}" fill="{}"/>"#,
            self.background.hex()
        );
        for shape in &self.shapes {
            svg_shape(&mut s, shape);
        }
        s.push_str("</svg>\n");
        s
    }

    /// The scene rasterized.
    pub fn rasterize(&self) -> Image {
        let mut img = Image {
            width: self.width,
            height: self.height,
            pixels: vec![
                [self.background.0, self.background.1, self.background.2];
                self.width as usize * self.height as usize
            ],
        };
        for shape in &self.shapes {
            img.draw(shape);
        }
        img
    }

    /// The scene as a PNG file's bytes.
    pub fn to_png(&self) -> Vec<u8> {
        let img = self.rasterize();
        png::encode(img.width, img.height, &img.pixels)
    }
}

fn num(v: f32) -> String {
    // Two decimals, trailing zeros dropped: compact and exact enough.
    let s = format!("{v:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.into()
    }
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn svg_stroke(stroke: Option<Stroke>, dash: Option<(f32, f32)>) -> String {
    let mut s = match stroke {
        Some(st) => format!(
            r#" stroke="{}" stroke-width="{}""#,
            st.color.hex(),
            num(st.width)
        ),
        None => String::from(r#" stroke="none""#),
    };
    if let Some((on, off)) = dash {
        let _ = write!(s, r#" stroke-dasharray="{} {}""#, num(on), num(off));
    }
    s
}

fn svg_fill(fill: Option<Color>) -> String {
    match fill {
        Some(c) => format!(r#" fill="{}""#, c.hex()),
        None => String::from(r#" fill="none""#),
    }
}

fn svg_shape(s: &mut String, shape: &Shape) {
    match shape {
        Shape::Line {
            from,
            to,
            stroke,
            dash,
        } => {
            let _ = writeln!(
                s,
                r#"<line x1="{}" y1="{}" x2="{}" y2="{}"{}/>"#,
                num(from.0),
                num(from.1),
                num(to.0),
                num(to.1),
                svg_stroke(Some(*stroke), *dash)
            );
        }
        Shape::Polyline {
            points,
            stroke,
            dash,
        } => {
            let pts: Vec<String> = points
                .iter()
                .map(|p| format!("{},{}", num(p.0), num(p.1)))
                .collect();
            let _ = writeln!(
                s,
                r#"<polyline points="{}" fill="none" stroke-linejoin="round"{}/>"#,
                pts.join(" "),
                svg_stroke(Some(*stroke), *dash)
            );
        }
        Shape::Rect {
            x,
            y,
            w,
            h,
            fill,
            stroke,
        } => {
            let _ = writeln!(
                s,
                r#"<rect x="{}" y="{}" width="{}" height="{}"{}{}/>"#,
                num(*x),
                num(*y),
                num(*w),
                num(*h),
                svg_fill(*fill),
                svg_stroke(*stroke, None)
            );
        }
        Shape::Circle {
            center,
            r,
            fill,
            stroke,
        } => {
            let _ = writeln!(
                s,
                r#"<circle cx="{}" cy="{}" r="{}"{}{}/>"#,
                num(center.0),
                num(center.1),
                num(*r),
                svg_fill(*fill),
                svg_stroke(*stroke, None)
            );
        }
        Shape::Text {
            at,
            text,
            scale,
            color,
            anchor,
            vertical,
        } => {
            let anchor = match anchor {
                Anchor::Start => "start",
                Anchor::Middle => "middle",
                Anchor::End => "end",
            };
            let (x, y) = (num(at.0), num(at.1));
            let rotate = if *vertical {
                format!(r#" transform="rotate(-90 {x} {y})""#)
            } else {
                String::new()
            };
            let _ = writeln!(
                s,
                r#"<text x="{x}" y="{y}" font-family="DejaVu Sans Mono, Menlo, Consolas, monospace" font-size="{}" fill="{}" text-anchor="{anchor}"{rotate} xml:space="preserve">{}</text>"#,
                10 * scale,
                color.hex(),
                escape(text)
            );
        }
    }
}

/// Row-major RGB pixels, top row first.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<[u8; 3]>,
}

fn clamp01(v: f32) -> f32 {
    v.clamp(0.0, 1.0)
}

/// Splits a line into its dashes (`(on, off)` pixels), or returns it whole.
fn dashes(a: (f32, f32), b: (f32, f32), dash: Option<(f32, f32)>) -> Vec<((f32, f32), (f32, f32))> {
    let Some((on, off)) = dash.filter(|(on, off)| *on > 0.0 && *off >= 0.0) else {
        return vec![(a, b)];
    };
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len = (dx * dx + dy * dy).sqrt();
    if len == 0.0 {
        return vec![];
    }
    let at = |t: f32| (a.0 + dx * t / len, a.1 + dy * t / len);
    let mut out = Vec::new();
    let mut t = 0.0;
    while t < len {
        out.push((at(t), at((t + on).min(len))));
        t += on + off;
    }
    out
}

impl Image {
    /// Blends `c` into pixel `(x, y)` at coverage `alpha` (quantized to eighths).
    fn blend(&mut self, x: i64, y: i64, c: Color, alpha: f32) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return;
        }
        let a = (clamp01(alpha) * 8.0).round() / 8.0;
        if a == 0.0 {
            return;
        }
        let i = y as usize * self.width as usize + x as usize;
        self.pixels[i] = c.over(self.pixels[i], a);
    }

    /// Pixel `(x, y)` (for tests).
    pub fn at(&self, x: u32, y: u32) -> [u8; 3] {
        self.pixels[y as usize * self.width as usize + x as usize]
    }

    fn fill_rect(&mut self, x: f32, y: f32, w: f32, h: f32, c: Color) {
        if w <= 0.0 || h <= 0.0 {
            return;
        }
        let (x1, y1) = (x + w, y + h);
        for py in y.floor() as i64..y1.ceil() as i64 {
            let cy = clamp01(y1.min(py as f32 + 1.0) - y.max(py as f32));
            for px in x.floor() as i64..x1.ceil() as i64 {
                let cx = clamp01(x1.min(px as f32 + 1.0) - x.max(px as f32));
                self.blend(px, py, c, cx * cy);
            }
        }
    }

    /// A segment with butt caps: coverage across times coverage along.
    fn segment(&mut self, a: (f32, f32), b: (f32, f32), st: Stroke) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len = (dx * dx + dy * dy).sqrt();
        if len == 0.0 {
            return;
        }
        let (ux, uy) = (dx / len, dy / len);
        let half = st.width / 2.0;
        let pad = half + 1.0;
        let (minx, maxx) = (a.0.min(b.0) - pad, a.0.max(b.0) + pad);
        let (miny, maxy) = (a.1.min(b.1) - pad, a.1.max(b.1) + pad);
        for py in miny.floor() as i64..maxy.ceil() as i64 {
            for px in minx.floor() as i64..maxx.ceil() as i64 {
                let (qx, qy) = (px as f32 + 0.5 - a.0, py as f32 + 0.5 - a.1);
                let along = qx * ux + qy * uy;
                let across = (qx * uy - qy * ux).abs();
                let cov = clamp01(half + 0.5 - across)
                    * clamp01(along + 0.5)
                    * clamp01(len - along + 0.5);
                self.blend(px, py, st.color, cov);
            }
        }
    }

    fn disc(&mut self, c: (f32, f32), r: f32, color: Color) {
        for py in (c.1 - r - 1.0).floor() as i64..(c.1 + r + 1.0).ceil() as i64 {
            for px in (c.0 - r - 1.0).floor() as i64..(c.0 + r + 1.0).ceil() as i64 {
                let d = ((px as f32 + 0.5 - c.0).powi(2) + (py as f32 + 0.5 - c.1).powi(2)).sqrt();
                self.blend(px, py, color, clamp01(r + 0.5 - d));
            }
        }
    }

    fn ring(&mut self, c: (f32, f32), r: f32, st: Stroke) {
        let outer = r + st.width / 2.0 + 1.0;
        for py in (c.1 - outer).floor() as i64..(c.1 + outer).ceil() as i64 {
            for px in (c.0 - outer).floor() as i64..(c.0 + outer).ceil() as i64 {
                let d = ((px as f32 + 0.5 - c.0).powi(2) + (py as f32 + 0.5 - c.1).powi(2)).sqrt();
                self.blend(
                    px,
                    py,
                    st.color,
                    clamp01(st.width / 2.0 + 0.5 - (d - r).abs()),
                );
            }
        }
    }

    fn text(
        &mut self,
        at: (f32, f32),
        text: &str,
        scale: u32,
        c: Color,
        anchor: Anchor,
        vertical: bool,
    ) {
        let s = scale.max(1) as i64;
        let width = font::text_width(text, scale.max(1)) as i64;
        let shift = match anchor {
            Anchor::Start => 0,
            Anchor::Middle => width / 2,
            Anchor::End => width,
        };
        let (ox, oy) = (at.0.round() as i64, at.1.round() as i64);
        let top = -(font::HEIGHT as i64) * s;
        for (i, ch) in text.chars().enumerate() {
            for col in 0..5u32 {
                for row in 0..font::ROWS {
                    if !font::pixel(ch, col, row) {
                        continue;
                    }
                    // (u, v): along the text and down from the baseline.
                    let u = i as i64 * font::ADVANCE as i64 * s + col as i64 * s - shift;
                    let v = top + row as i64 * s;
                    for dy in 0..s {
                        for dx in 0..s {
                            let (x, y) = if vertical {
                                // rotate(-90): (u, v) -> (v, -u).
                                (ox + v + dy, oy - u - dx - 1)
                            } else {
                                (ox + u + dx, oy + v + dy)
                            };
                            self.blend(x, y, c, 1.0);
                        }
                    }
                }
            }
        }
    }

    fn draw(&mut self, shape: &Shape) {
        match shape {
            Shape::Line {
                from,
                to,
                stroke,
                dash,
            } => {
                for (a, b) in dashes(*from, *to, *dash) {
                    self.segment(a, b, *stroke);
                }
            }
            Shape::Polyline {
                points,
                stroke,
                dash,
            } => {
                for w in points.windows(2) {
                    for (a, b) in dashes(w[0], w[1], *dash) {
                        self.segment(a, b, *stroke);
                    }
                }
                if dash.is_none() && points.len() > 2 {
                    for p in &points[1..points.len() - 1] {
                        self.disc(*p, stroke.width / 2.0, stroke.color);
                    }
                }
            }
            Shape::Rect {
                x,
                y,
                w,
                h,
                fill,
                stroke,
            } => {
                if let Some(c) = fill {
                    self.fill_rect(*x, *y, *w, *h, *c);
                }
                if let Some(st) = stroke {
                    // Four bands centred on the edges, corners drawn once.
                    let (sw, hw) = (st.width, st.width / 2.0);
                    self.fill_rect(x - hw, y - hw, w + sw, sw, st.color);
                    self.fill_rect(x - hw, y + h - hw, w + sw, sw, st.color);
                    self.fill_rect(x - hw, y + hw, sw, h - sw, st.color);
                    self.fill_rect(x + w - hw, y + hw, sw, h - sw, st.color);
                }
            }
            Shape::Circle {
                center,
                r,
                fill,
                stroke,
            } => {
                if let Some(c) = fill {
                    self.disc(*center, *r, *c);
                }
                if let Some(st) = stroke {
                    self.ring(*center, *r, *st);
                }
            }
            Shape::Text {
                at,
                text,
                scale,
                color,
                anchor,
                vertical,
            } => self.text(*at, text, *scale, *color, *anchor, *vertical),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crisp_lines_and_rects_cover_whole_pixels() {
        let mut sc = Scene::new(20, 10);
        sc.line((2.0, 3.5), (12.0, 3.5), Color::BLACK, 1.0);
        sc.fill_rect(5.0, 6.0, 2.0, 2.0, Color(255, 0, 0));
        let img = sc.rasterize();
        assert_eq!(img.at(2, 3), [0, 0, 0]);
        assert_eq!(img.at(11, 3), [0, 0, 0]);
        assert_eq!(img.at(12, 3), [255, 255, 255], "butt cap");
        assert_eq!(img.at(5, 2), [255, 255, 255]);
        assert_eq!(img.at(5, 4), [255, 255, 255]);
        assert_eq!(img.at(6, 7), [255, 0, 0]);
        assert_eq!(img.at(7, 7), [255, 255, 255]);
        // Half a pixel covered: half blended (quantized to eighths).
        let mut sc = Scene::new(4, 4);
        sc.fill_rect(1.0, 0.0, 0.5, 4.0, Color::BLACK);
        assert_eq!(sc.rasterize().at(1, 1), [128, 128, 128]);
    }

    #[test]
    fn text_lands_where_the_anchor_says() {
        let mut sc = Scene::new(40, 20);
        sc.text((20.0, 10.0), "|", 1, Color::BLACK, Anchor::Middle);
        let img = sc.rasterize();
        // A one-character text 5 wide centred at 20: columns 18..23, its bar at 20.
        assert_eq!(img.at(20, 3), [0, 0, 0]);
        assert_eq!(img.at(20, 9), [0, 0, 0]);
        assert_eq!(
            img.at(20, 10),
            [255, 255, 255],
            "baseline is below the glyph"
        );
        assert_eq!(img.at(19, 5), [255, 255, 255]);
        // Vertical: the bar lies along x, above the origin's row.
        let mut sc = Scene::new(40, 40);
        sc.shapes.push(Shape::Text {
            at: (20.0, 20.0),
            text: "-".into(),
            scale: 1,
            color: Color::BLACK,
            anchor: Anchor::Start,
            vertical: true,
        });
        let img = sc.rasterize();
        // '-' is row 3 of columns 0..5: after the turn, column x = 20 - 7 + 3, rows 15..20.
        for y in 15..20 {
            assert_eq!(img.at(16, y), [0, 0, 0], "y {y}");
        }
        assert_eq!(img.at(16, 14), [255, 255, 255]);
    }

    #[test]
    fn svg_names_every_shape() {
        let mut sc = Scene::new(100, 50);
        sc.line((0.0, 0.0), (10.0, 10.0), Color::BLACK, 1.5);
        sc.dashed((0.0, 5.0), (50.0, 5.0), Color(200, 0, 0), 1.0, (4.0, 2.0));
        sc.polyline(
            vec![(0.0, 0.0), (5.0, 5.0), (9.0, 2.0)],
            Color::BLACK,
            2.0,
            None,
        );
        sc.rect((1.0, 2.0, 3.0, 4.0), Some(Color::WHITE), None);
        sc.circle(
            (5.0, 5.0),
            2.0,
            None,
            Some(Stroke {
                color: Color::BLACK,
                width: 1.0,
            }),
        );
        sc.text((3.0, 4.0), "a < b & c", 2, Color::BLACK, Anchor::End);
        sc.vertical_text((3.0, 40.0), "ms", 1, Color::BLACK);
        let svg = sc.to_svg();
        for needle in [
            "<svg xmlns",
            r##"<line x1="0" y1="0" x2="10" y2="10" stroke="#000000" stroke-width="1.5"/>"##,
            r#"stroke-dasharray="4 2""#,
            r#"<polyline points="0,0 5,5 9,2""#,
            r##"<rect x="1" y="2" width="3" height="4" fill="#ffffff" stroke="none"/>"##,
            r##"<circle cx="5" cy="5" r="2" fill="none" stroke="#000000""##,
            r#"font-size="20""#,
            "a &lt; b &amp; c",
            r#"transform="rotate(-90 3 40)""#,
            "</svg>",
        ] {
            assert!(svg.contains(needle), "{needle} missing:\n{svg}");
        }
    }
}
