//! The SVG of an episode: the animated one, which loops in any browser
//! (SMIL, no script), and still frames of chosen timesteps, drawn without
//! text so that resvg rasterises them without fonts.
//!
//! Timestep `t` is shown exactly at `t * step_ms`; agents and trails move
//! linearly in between. The step counter and the collision marks of step `t`
//! (the move from `t - 1` to `t`) show from half a step before that to half
//! a step after. The last timestep is held for [`HOLD_STEPS`] steps, then the
//! animation starts over.

use std::fmt::Write as _;

use anyhow::{Result, bail};
use cpl_common::Cell;

use super::{Collision, CollisionKind, Episode};

/// Steps the last timestep stays on screen before the animation loops.
pub const HOLD_STEPS: usize = 3;

const COLLISION: &str = "#e00000";
const OBSTACLE: &str = "#3a3a3a";
const GRID_LINE: &str = "#e2e2e2";
const INK: &str = "#222";
const WHITE: &str = "#fff";
const SVG_NS: &str = "http://www.w3.org/2000/svg";

/// Agent colours: tab10 without its red (collision marks) and grey
/// (obstacles); agents past these get hues a golden angle apart.
const PALETTE: [[u8; 3]; 8] = [
    [0x1f, 0x77, 0xb4],
    [0xff, 0x7f, 0x0e],
    [0x2c, 0xa0, 0x2c],
    [0x94, 0x67, 0xbd],
    [0x8c, 0x56, 0x4b],
    [0xe3, 0x77, 0xc2],
    [0xbc, 0xbd, 0x22],
    [0x17, 0xbe, 0xcf],
];

/// The fill colour of agent `i` (and the outline of its goal).
pub fn agent_colour(i: usize) -> [u8; 3] {
    if let Some(&c) = PALETTE.get(i) {
        return c;
    }
    let hue = (i as f64 * 137.508) % 360.0;
    // HSL with saturation 0.65 and lightness 0.45, to RGB.
    let chroma = (1.0 - (2.0 * 0.45f64 - 1.0).abs()) * 0.65;
    let x = chroma * (1.0 - ((hue / 60.0) % 2.0 - 1.0).abs());
    let (r, g, b) = match (hue / 60.0) as u32 {
        0 => (chroma, x, 0.0),
        1 => (x, chroma, 0.0),
        2 => (0.0, chroma, x),
        3 => (0.0, x, chroma),
        4 => (x, 0.0, chroma),
        _ => (chroma, 0.0, x),
    };
    let m = 0.45 - chroma / 2.0;
    [r, g, b].map(|v| ((v + m) * 255.0).round() as u8)
}

fn colour(i: usize) -> String {
    let [r, g, b] = agent_colour(i);
    format!("#{r:02x}{g:02x}{b:02x}")
}

/// Pixel size and pace.
#[derive(Clone, Copy, Debug)]
pub struct Style {
    cell: u32,
    step_ms: u32,
}

impl Style {
    pub fn new(cell: u32, step_ms: u32) -> Result<Style> {
        if !(4..=200).contains(&cell) {
            bail!("--cell {cell}: expected 4 to 200 pixels per cell");
        }
        if step_ms == 0 {
            bail!("--step-ms must be at least 1");
        }
        Ok(Style { cell, step_ms })
    }

    pub fn cell(&self) -> u32 {
        self.cell
    }

    /// Height of the band above the grid (caption and step counter).
    pub fn band(&self) -> u32 {
        (self.cell + self.cell / 8).max(18)
    }
}

/// A number for an attribute: at most two decimals, no trailing zeros.
fn n(v: f64) -> String {
    format!("{}", (v * 100.0).round() / 100.0)
}

/// Where things go in one frame.
struct Layout<'a> {
    ep: &'a Episode,
    c: f64,
    band: f64,
    width: f64,
    height: f64,
}

impl<'a> Layout<'a> {
    fn new(ep: &'a Episode, style: &Style) -> Layout<'a> {
        let c = style.cell as f64;
        let band = style.band() as f64;
        let g = &ep.instance.grid;
        Layout { ep, c, band, width: g.width() as f64 * c, height: band + g.height() as f64 * c }
    }

    /// Top-left corner of a cell.
    fn corner(&self, cell: Cell) -> (f64, f64) {
        let (x, y) = self.ep.instance.grid.xy(cell);
        (x as f64 * self.c, self.band + y as f64 * self.c)
    }

    fn centre(&self, cell: Cell) -> (f64, f64) {
        let (x, y) = self.corner(cell);
        (x + self.c / 2.0, y + self.c / 2.0)
    }

    /// The background, the grid lines, the obstacles and the goals.
    fn board(&self, s: &mut String) {
        let (c, grid) = (self.c, &self.ep.instance.grid);
        let _ = write!(s, r#"<rect width="{}" height="{}" fill="{WHITE}"/>"#, n(self.width), n(self.height));
        let mut lines = String::new();
        for x in 0..=grid.width() {
            let _ = write!(lines, "M{} {}v{}", n(x as f64 * c), n(self.band), n(self.height - self.band));
        }
        for y in 0..=grid.height() {
            let _ = write!(lines, "M0 {}h{}", n(self.band + y as f64 * c), n(self.width));
        }
        let _ = write!(s, r#"<path d="{lines}" stroke="{GRID_LINE}" stroke-width="1" fill="none"/>"#);
        let mut blocks = String::new();
        for cell in (0..grid.num_cells() as Cell).filter(|&cell| grid.is_blocked(cell)) {
            let (x, y) = self.corner(cell);
            let _ = write!(blocks, "M{} {}h{c}v{c}h-{c}z", n(x), n(y));
        }
        if !blocks.is_empty() {
            let _ = write!(s, r#"<path d="{blocks}" fill="{OBSTACLE}"/>"#);
        }
        let inset = c * 0.12;
        let stroke = (c / 10.0).max(1.5);
        for (i, &goal) in self.ep.instance.goals.iter().enumerate() {
            let (x, y) = self.corner(goal);
            let _ = write!(
                s,
                r#"<rect x="{}" y="{}" width="{w}" height="{w}" fill="none" stroke="{}" stroke-width="{}"/>"#,
                n(x + inset),
                n(y + inset),
                colour(i),
                n(stroke),
                w = n(c - 2.0 * inset),
            );
        }
    }

    /// Agent `i`'s trail through the cells it entered up to timestep
    /// `upto`; `extra` goes inside the element (an animation).
    fn trail(&self, s: &mut String, i: usize, upto: usize, dash: Option<f64>, extra: &str) {
        let k = self.ep.agents();
        let mut d = String::new();
        let mut last = None;
        for t in 0..=upto {
            let cell = self.ep.trajectory[t * k + i];
            if last != Some(cell) {
                let (x, y) = self.centre(cell);
                let _ = write!(d, "{}{} {}", if last.is_none() { "M" } else { "L" }, n(x), n(y));
                last = Some(cell);
            }
        }
        if !d.contains('L') {
            return;
        }
        let dash =
            dash.map_or(String::new(), |l| format!(r#" stroke-dasharray="{l} {l}" stroke-dashoffset="{l}""#, l = n(l)));
        let _ = write!(
            s,
            r#"<path d="{d}" fill="none" stroke="{}" stroke-opacity="0.45" stroke-width="{}"{dash}>{extra}</path>"#,
            colour(i),
            n(self.c * 0.2),
        );
    }

    /// Agent `i` drawn around (0, 0), to be translated to its cell.
    fn agent_body(&self, s: &mut String, i: usize, label: bool) {
        let _ = write!(s, r#"<circle r="{}" fill="{}"/>"#, n(self.c * 0.36), colour(i));
        if label {
            let _ = write!(
                s,
                r#"<text font-size="{}" fill="{WHITE}" text-anchor="middle" dy="0.35em">{i}</text>"#,
                n(self.c * 0.4)
            );
        }
    }

    /// The marks of one step's collisions: a ring around every agent
    /// stopped (or involved), a cross on a contested cell, a bar across a
    /// swapped edge; a dashed ring for a move into an obstacle.
    fn marks(&self, s: &mut String, collisions: &[&Collision]) {
        let c = self.c;
        let stroke = n((c / 10.0).max(1.5));
        let mut drawn: Vec<CollisionKind> = Vec::new();
        for col in collisions {
            let (x, y) = self.centre(self.ep.at(col.step)[col.agent]);
            let dashed = if col.kind == CollisionKind::Obstacle { r#" stroke-dasharray="3 2""# } else { "" };
            let _ = write!(
                s,
                r#"<circle cx="{}" cy="{}" r="{}" fill="none" stroke="{COLLISION}" stroke-width="{stroke}"{dashed}/>"#,
                n(x),
                n(y),
                n(c * 0.47)
            );
            let same = |k: &CollisionKind| match (k, col.kind) {
                (CollisionKind::Swap(a, b), CollisionKind::Swap(p, q)) => (*a, *b) == (p, q) || (*a, *b) == (q, p),
                (k, kind) => *k == kind,
            };
            if drawn.iter().any(same) {
                continue;
            }
            match col.kind {
                CollisionKind::Vertex(cell) => {
                    let (x, y) = self.corner(cell);
                    let (a, b) = (c * 0.2, c * 0.8);
                    let _ = write!(
                        s,
                        r#"<path d="M{} {}L{} {}M{} {}L{} {}" stroke="{COLLISION}" stroke-width="{stroke}"/>"#,
                        n(x + a),
                        n(y + a),
                        n(x + b),
                        n(y + b),
                        n(x + b),
                        n(y + a),
                        n(x + a),
                        n(y + b)
                    );
                }
                CollisionKind::Swap(from, to) => {
                    // Along the edge the two cells share, centred on it.
                    let ((x0, y0), (x1, y1)) = (self.centre(from), self.centre(to));
                    let (mx, my) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
                    let (hx, hy) = if y0 == y1 { (0.0, c * 0.4) } else { (c * 0.4, 0.0) };
                    let _ = write!(
                        s,
                        r#"<path d="M{} {}L{} {}" stroke="{COLLISION}" stroke-width="{}" stroke-linecap="round"/>"#,
                        n(mx - hx),
                        n(my - hy),
                        n(mx + hx),
                        n(my + hy),
                        n(c * 0.16)
                    );
                }
                CollisionKind::Blocked | CollisionKind::Obstacle => {}
            }
            drawn.push(col.kind);
        }
    }

    fn collisions_at(&self, step: usize) -> Vec<&'a Collision> {
        self.ep.collisions.iter().filter(|c| c.step == step).collect()
    }
}

/// The caption: who solved it and the totals the file reports.
fn caption(ep: &Episode) -> String {
    let solver = ep.get("solver").unwrap_or("?");
    // A checkpoint path is long; its file stem names the model.
    let solver = solver
        .strip_prefix("checkpoint:")
        .and_then(|p| std::path::Path::new(p).file_stem()?.to_str())
        .unwrap_or(solver);
    let mut s = solver.to_string();
    for (key, label) in [("makespan", "MS"), ("ca", "CA"), ("co", "CO")] {
        if let Some(v) = ep.get(key) {
            let _ = write!(s, " · {label} {v}");
        }
    }
    if ep.get("solved") == Some("0") {
        s.push_str(" · unsolved");
    }
    s
}

/// `text` safe inside an SVG/XML element or a double-quoted attribute.
pub fn xml_escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// The loop's timing: every timestep, then the last one held.
struct Clock {
    step_ms: f64,
    /// Timesteps in the episode.
    timesteps: usize,
    /// The attributes every animation shares: its length, looping.
    timing: String,
}

/// The animations' heads: an element and the attribute it animates.
const MOVE: &str = r#"animateTransform attributeName="transform" type="translate""#;
const DASH: &str = r#"animate attributeName="stroke-dashoffset""#;
const FADE: &str = r#"animate attributeName="opacity""#;

impl Clock {
    fn new(ep: &Episode, style: &Style) -> Clock {
        let timesteps = ep.timesteps();
        let ms = (timesteps - 1 + HOLD_STEPS) as f64 * style.step_ms as f64;
        let timing = format!(r#"dur="{}ms" repeatCount="indefinite""#, n(ms));
        Clock { step_ms: style.step_ms as f64, timesteps, timing }
    }

    fn total_ms(&self) -> f64 {
        (self.timesteps - 1 + HOLD_STEPS) as f64 * self.step_ms
    }

    /// The loop fraction at which timestep `t`'s display window opens
    /// (half a step before it is reached).
    fn opens(&self, t: usize) -> f64 {
        ((t as f64 - 0.5).max(0.0) * self.step_ms / self.total_ms()).min(1.0)
    }

    /// One looping animation; `key_times` makes it discrete (each value
    /// holds from its time to the next), else values are spread evenly and
    /// interpolated.
    fn animation(&self, s: &mut String, head: &str, values: &str, key_times: Option<&str>) {
        let discrete = key_times.map_or(String::new(), |k| format!(r#" calcMode="discrete" keyTimes="{k}""#));
        let _ = write!(s, r#"<{head} values="{values}"{discrete} {}/>"#, self.timing);
    }

    /// A linear animation through one value per timestep, the last held.
    fn linear(&self, s: &mut String, head: &str, value: impl Fn(usize) -> String) {
        let values: Vec<String> = (0..self.timesteps + HOLD_STEPS).map(|t| value(t.min(self.timesteps - 1))).collect();
        self.animation(s, head, &values.join(";"), None);
    }

    /// Shows its parent only during step `t`'s window (the last timestep's
    /// lasts to the end of the loop).
    fn shown_at(&self, s: &mut String, t: usize) {
        let (from, to) = (self.opens(t), if t + 1 < self.timesteps { self.opens(t + 1) } else { 1.0 });
        let (values, times) = match (from > 0.0, to < 1.0) {
            (true, true) => ("0;1;0", format!("0;{from:.5};{to:.5}")),
            (true, false) => ("0;1", format!("0;{from:.5}")),
            (false, true) => ("1;0", format!("0;{to:.5}")),
            (false, false) => return,
        };
        self.animation(s, FADE, values, Some(&times));
    }
}

/// The root element, `width` by `height` pixels.
fn open_svg(s: &mut String, width: f64, height: f64) {
    let _ = write!(
        s,
        r#"<svg xmlns="{SVG_NS}" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif">"#,
        w = n(width),
        h = n(height)
    );
}

/// The animated SVG of the whole episode, looping.
pub fn animated_svg(ep: &Episode, style: &Style) -> String {
    let lay = Layout::new(ep, style);
    let clock = Clock::new(ep, style);
    let (c, band, k, last) = (lay.c, lay.band, ep.agents(), ep.timesteps() - 1);
    let mut s = String::with_capacity(16 * 1024);
    open_svg(&mut s, lay.width, lay.height);
    let _ = write!(s, "<title>{}</title>", xml_escape(&caption(ep)));
    lay.board(&mut s);
    for i in 0..k {
        // The trail is dashed as long as itself and shifted, so exactly the
        // part walked so far shows: every move is one cell long.
        let moves = |t: usize| (1..=t).filter(|&u| ep.at(u)[i] != ep.at(u - 1)[i]).count() as f64 * c;
        let total = moves(last);
        let mut anim = String::new();
        clock.linear(&mut anim, DASH, |t| n(total - moves(t)));
        lay.trail(&mut s, i, last, Some(total), &anim);
    }
    for i in 0..k {
        let (x, y) = lay.centre(ep.at(0)[i]);
        let _ = write!(s, r#"<g transform="translate({},{})">"#, n(x), n(y));
        clock.linear(&mut s, MOVE, |t| {
            let (x, y) = lay.centre(ep.at(t)[i]);
            format!("{},{}", n(x), n(y))
        });
        lay.agent_body(&mut s, i, true);
        s.push_str("</g>");
    }
    // Marks go over the agents they ring.
    for t in 1..=last {
        let collisions = lay.collisions_at(t);
        if !collisions.is_empty() {
            s.push_str(r#"<g opacity="0">"#);
            clock.shown_at(&mut s, t);
            lay.marks(&mut s, &collisions);
            s.push_str("</g>");
        }
    }
    // The band: "step", a clipped window onto a column of step numbers that
    // slides one number per step, then the total and the caption.
    let font = band * 0.5;
    let char_w = font * 0.6;
    let left = c * 0.3;
    let digits = last.to_string().len() as f64;
    let number_end = left + char_w * (5.0 + digits);
    let baseline = n(band * 0.7);
    let _ = write!(
        s,
        r#"<g font-family="monospace" font-size="{}" fill="{INK}"><text x="{}" y="{baseline}">step</text>"#,
        n(font),
        n(left)
    );
    let _ = write!(
        s,
        r#"<clipPath id="counter"><rect x="{}" width="{}" height="{}"/></clipPath><g clip-path="url(#counter)"><g>"#,
        n(left + char_w * 4.5),
        n(char_w * (digits + 0.5) + 2.0),
        n(band)
    );
    let offsets: Vec<String> = (0..=last).map(|t| format!("0,{}", n(-(t as f64) * band))).collect();
    let times: Vec<String> = (0..=last).map(|t| format!("{:.5}", clock.opens(t))).collect();
    clock.animation(&mut s, MOVE, &offsets.join(";"), Some(&times.join(";")));
    for t in 0..=last {
        let y = n(t as f64 * band + band * 0.7);
        let _ = write!(s, r#"<text x="{}" y="{y}" text-anchor="end">{t}</text>"#, n(number_end));
    }
    // The caption only where it fits; the title always has it.
    let mut tail = format!("/ {last}");
    let with_caption = format!("{tail} · {}", caption(ep));
    if number_end + char_w * (1.0 + with_caption.chars().count() as f64) <= lay.width {
        tail = with_caption;
    }
    let _ = write!(s, r#"</g></g><text x="{}" y="{baseline}">{}</text></g>"#, n(number_end + char_w), xml_escape(&tail));
    s.push_str("</svg>\n");
    s
}

/// Still frames of `steps`, side by side, each with its timestep drawn in
/// seven-segment digits above it (resvg draws no text without fonts).
pub fn still_svg(ep: &Episode, steps: &[usize], style: &Style) -> String {
    let lay = Layout::new(ep, style);
    let gap = (lay.c / 2.0).round();
    let frames = steps.len().max(1) as f64;
    let width = frames * lay.width + (frames - 1.0) * gap;
    let mut s = String::with_capacity(8 * 1024 * steps.len());
    open_svg(&mut s, width, lay.height);
    let _ = write!(s, r#"<rect width="{}" height="{}" fill="{WHITE}"/>"#, n(width), n(lay.height));
    for (f, &t) in steps.iter().enumerate() {
        let _ = write!(s, r#"<g transform="translate({},0)">"#, n(f as f64 * (lay.width + gap)));
        lay.board(&mut s);
        for i in 0..ep.agents() {
            lay.trail(&mut s, i, t, None, "");
        }
        for (i, &cell) in ep.at(t).iter().enumerate() {
            let (x, y) = lay.centre(cell);
            let _ = write!(s, r#"<g transform="translate({},{})">"#, n(x), n(y));
            lay.agent_body(&mut s, i, false);
            s.push_str("</g>");
        }
        lay.marks(&mut s, &lay.collisions_at(t));
        let h = lay.band * 0.6;
        let _ = write!(
            s,
            r#"<path d="{}" stroke="{INK}" stroke-width="{}" stroke-linecap="round" fill="none"/></g>"#,
            seven_segment(t, lay.c * 0.3, lay.band * 0.2, h),
            n(h / 8.0)
        );
    }
    s.push_str("</svg>\n");
    s
}

/// Path data of `value` in seven-segment digits of height `h`, top-left at
/// `(x, y)`.
fn seven_segment(value: usize, x: f64, y: f64, h: f64) -> String {
    // Segments a-g as bits 0-6: top, top right, bottom right, bottom,
    // bottom left, top left, middle.
    const DIGITS: [u8; 10] = [0x3f, 0x06, 0x5b, 0x4f, 0x66, 0x6d, 0x7d, 0x07, 0x7f, 0x6f];
    let w = h / 2.0;
    let ends = [
        ((0.0, 0.0), (w, 0.0)),
        ((w, 0.0), (w, h / 2.0)),
        ((w, h / 2.0), (w, h)),
        ((0.0, h), (w, h)),
        ((0.0, h / 2.0), (0.0, h)),
        ((0.0, 0.0), (0.0, h / 2.0)),
        ((0.0, h / 2.0), (w, h / 2.0)),
    ];
    let mut d = String::new();
    for (place, digit) in value.to_string().bytes().enumerate() {
        let left = x + place as f64 * (w + h * 0.3);
        let bits = DIGITS[(digit - b'0') as usize];
        for (segment, ((x0, y0), (x1, y1))) in ends.iter().enumerate() {
            if bits & (1 << segment) != 0 {
                let _ = write!(d, "M{} {}L{} {}", n(left + x0), n(y + y0), n(left + x1), n(y + y1));
            }
        }
    }
    d
}
