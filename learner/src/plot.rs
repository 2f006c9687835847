//! `cpl-learner plot`: learning curves as one SVG. Each input is a run
//! folder (its `curve.csv`) or a curve file; every curve is drawn in its
//! own colour, in ten panels: SR, CA, MS, loss and mean Q, against episodes
//! (left) and wall clock (right), with the stage changes marked.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use cpl_actor::render::xml_escape as escape;

/// One run's curve: the rows of its `curve.csv`.
#[derive(Clone, Debug)]
pub struct Curve {
    pub name: String,
    pub episodes: Vec<f64>,
    pub seconds: Vec<f64>,
    pub stages: Vec<u8>,
    /// Per panel (see [`PANELS`]): the column, if the file has it.
    pub series: Vec<Option<Vec<f64>>>,
}

/// The panels: title, the curve.csv column, what the value is.
pub const PANELS: [(&str, &str, &str); 5] = [
    ("SR", "success_rate", "training success rate, over the stage's latest episodes"),
    ("CA", "collisions", "collisions with agents per episode"),
    ("MS", "mean_len", "episode length (makespan, the step cap when unsolved)"),
    ("loss", "loss", "TD loss of the latest update"),
    ("mean Q", "q_mean", "mean Q of the chosen actions in the latest batch"),
];

const COLOURS: [&str; 8] = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2"];

impl Curve {
    /// Reads `path`: a run folder (its curve.csv) or a curve file.
    pub fn read(path: &Path) -> Result<Curve> {
        let (file, name) = if path.is_dir() {
            (path.join("curve.csv"), path.file_name().map(|n| n.to_string_lossy().into_owned()))
        } else {
            (path.to_path_buf(), path.file_stem().map(|n| n.to_string_lossy().into_owned()))
        };
        let text = std::fs::read_to_string(&file).with_context(|| format!("cannot read {}", file.display()))?;
        Curve::parse(&text, name.unwrap_or_else(|| "curve".into())).with_context(|| file.display().to_string())
    }

    /// Parses curve.csv text (the header names the columns; a row may lack
    /// trailing columns the header has, as a curve resumed across the
    /// addition of a column does).
    pub fn parse(text: &str, name: String) -> Result<Curve> {
        let mut lines = text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty());
        let Some((_, header)) = lines.next() else { bail!("empty: expected a header line") };
        let columns: Vec<&str> = header.split(',').map(str::trim).collect();
        let find = |c: &str| columns.iter().position(|h| *h == c);
        let need = |c: &str| find(c).with_context(|| format!("line 1: no `{c}` column in the header: {header}"));
        let (ep, st, sec) = (need("episodes")?, need("stage")?, need("seconds")?);
        let mut curve = Curve {
            name,
            episodes: Vec::new(),
            seconds: Vec::new(),
            stages: Vec::new(),
            series: PANELS.iter().map(|p| find(p.1).map(|_| Vec::new())).collect(),
        };
        for (i, line) in lines {
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            if fields.len() > columns.len() {
                bail!("line {}: {} fields, the header has {}", i + 1, fields.len(), columns.len());
            }
            let number = |at: usize| -> Result<Option<f64>> {
                match fields.get(at) {
                    None => Ok(None),
                    Some(v) => v
                        .parse::<f64>()
                        .map(Some)
                        .with_context(|| format!("line {}: {} '{v}' is not a number", i + 1, columns[at])),
                }
            };
            let must = |at: usize| number(at)?.with_context(|| format!("line {}: no {}", i + 1, columns[at]));
            curve.episodes.push(must(ep)?);
            curve.seconds.push(must(sec)?);
            let stage = must(st)?;
            if !matches!(stage, 1.0 | 2.0 | 3.0) {
                bail!("line {}: stage {stage}: expected 1, 2 or 3", i + 1);
            }
            curve.stages.push(stage as u8);
            for (series, panel) in curve.series.iter_mut().zip(PANELS) {
                if let Some(s) = series {
                    // A row from before the column existed has no value: NaN breaks the line.
                    s.push(number(find(panel.1).expect("the column is there"))?.unwrap_or(f64::NAN));
                }
            }
        }
        if curve.episodes.is_empty() {
            bail!("no rows under the header");
        }
        Ok(curve)
    }

    /// Where a stage begins: (stage, episodes, seconds) of its first row.
    fn stage_starts(&self) -> Vec<(u8, f64, f64)> {
        let mut out = Vec::new();
        for i in 1..self.stages.len() {
            if self.stages[i] != self.stages[i - 1] {
                out.push((self.stages[i], self.episodes[i - 1], self.seconds[i - 1]));
            }
        }
        out
    }
}

/// Where `plot` writes without `--out`: `curves.svg` in the first run
/// folder, or beside the first curve file.
pub fn default_out(first: &Path) -> PathBuf {
    if first.is_dir() { first.join("curves.svg") } else { first.with_extension("svg") }
}

/// Ticks for `lo..hi`: about five round values.
fn ticks(lo: f64, hi: f64) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / 4.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|s| span / s <= 5.0).unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|i| i as f64 * step).collect()
}

fn label(v: f64) -> String {
    if v == 0.0 {
        "0".into()
    } else if v.abs() >= 1000.0 {
        format!("{:.0}k", v / 1000.0)
    } else if v.abs() >= 10.0 || v.fract() == 0.0 {
        format!("{v:.0}")
    } else {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

const PANEL_W: f64 = 440.0;
const PANEL_H: f64 = 170.0;
const LEFT: f64 = 60.0;
const GAP_X: f64 = 50.0;
const TOP: f64 = 84.0;
const GAP_Y: f64 = 60.0;

/// The SVG of `curves`.
pub fn svg(curves: &[Curve]) -> String {
    let width = LEFT + 2.0 * PANEL_W + GAP_X + 20.0;
    let height = TOP + PANELS.len() as f64 * (PANEL_H + GAP_Y);
    let mut s = String::new();
    let _ = writeln!(
        s,
        r##"<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="12">"##
    );
    let _ = writeln!(s, r##"<rect width="100%" height="100%" fill="white"/>"##);
    // The legend: one entry per curve.
    let mut x = LEFT;
    for (c, colour) in curves.iter().zip(COLOURS.iter().cycle()) {
        let _ = writeln!(
            s,
            r##"<g class="legend"><line x1="{x}" y1="24" x2="{}" y2="24" stroke="{colour}" stroke-width="3"/><text x="{}" y="28">{}</text></g>"##,
            x + 24.0,
            x + 30.0,
            escape(&c.name)
        );
        x += 40.0 + 7.0 * c.name.chars().count() as f64;
    }
    let _ = writeln!(s, r##"<text x="{LEFT}" y="48" fill="#555">dashed: a stage begins (stage number above the line)</text>"##);
    for (row, (title, _, what)) in PANELS.iter().enumerate() {
        let y0 = TOP + row as f64 * (PANEL_H + GAP_Y);
        for (col, clock) in [false, true].into_iter().enumerate() {
            let x0 = LEFT + col as f64 * (PANEL_W + GAP_X);
            panel(&mut s, curves, row, clock, (x0, y0), title, what);
        }
    }
    s.push_str("</svg>\n");
    s
}

fn panel(s: &mut String, curves: &[Curve], row: usize, clock: bool, (x0, y0): (f64, f64), title: &str, what: &str) {
    let hours = curves.iter().flat_map(|c| c.seconds.iter()).fold(0f64, |m, &v| m.max(v)) >= 7200.0;
    let unit = if hours { 3600.0 } else { 60.0 };
    let xs = |c: &Curve| -> Vec<f64> {
        if clock { c.seconds.iter().map(|v| v / unit).collect() } else { c.episodes.clone() }
    };
    let data: Vec<(Vec<f64>, &Vec<f64>)> =
        curves.iter().filter_map(|c| c.series[row].as_ref().map(|ys| (xs(c), ys))).collect();
    let _ = writeln!(s, r##"<g class="panel" data-panel="{title}" data-x="{}">"##, if clock { "clock" } else { "episodes" });
    let _ = writeln!(
        s,
        r##"<rect x="{x0}" y="{y0}" width="{PANEL_W}" height="{PANEL_H}" fill="none" stroke="#999"/>"##
    );
    let xlabel = if clock { if hours { "hours" } else { "minutes" } } else { "episodes" };
    let _ = writeln!(
        s,
        r##"<text x="{x0}" y="{}" font-weight="bold">{title}<tspan font-weight="normal" fill="#555"> — {}</tspan></text>"##,
        y0 - 8.0,
        escape(what)
    );
    let _ = writeln!(s, r##"<text x="{}" y="{}" text-anchor="middle">{xlabel}</text>"##, x0 + PANEL_W / 2.0, y0 + PANEL_H + 34.0);
    let finite = |v: &&f64| v.is_finite();
    let all_x: Vec<f64> = data.iter().flat_map(|d| d.0.iter()).copied().collect();
    let all_y: Vec<f64> = data.iter().flat_map(|d| d.1.iter().filter(finite)).copied().collect();
    if all_y.is_empty() {
        let _ = writeln!(
            s,
            r##"<text x="{}" y="{}" text-anchor="middle" fill="#999">not recorded in these curves</text>"##,
            x0 + PANEL_W / 2.0,
            y0 + PANEL_H / 2.0
        );
        s.push_str("</g>\n");
        return;
    }
    let range = |v: &[f64]| v.iter().fold((f64::MAX, f64::MIN), |(lo, hi), &x| (lo.min(x), hi.max(x)));
    let (x_lo, x_hi) = (0.0, range(&all_x).1.max(1e-9));
    let (mut y_lo, mut y_hi) = range(&all_y);
    if title == "SR" {
        (y_lo, y_hi) = (0.0, 1.0);
    }
    if y_hi - y_lo < 1e-9 {
        (y_lo, y_hi) = (y_lo - 0.5, y_hi + 0.5);
    }
    let pad = (y_hi - y_lo) * 0.05;
    if title != "SR" {
        (y_lo, y_hi) = (y_lo - pad, y_hi + pad);
    }
    let px = |x: f64| x0 + (x - x_lo) / (x_hi - x_lo) * PANEL_W;
    let py = |y: f64| y0 + PANEL_H - (y - y_lo) / (y_hi - y_lo) * PANEL_H;
    for t in ticks(x_lo, x_hi) {
        let _ = writeln!(
            s,
            r##"<line x1="{0:.1}" y1="{1}" x2="{0:.1}" y2="{2}" stroke="#eee"/><text x="{0:.1}" y="{3}" text-anchor="middle" fill="#555">{4}</text>"##,
            px(t),
            y0,
            y0 + PANEL_H,
            y0 + PANEL_H + 16.0,
            label(t)
        );
    }
    for t in ticks(y_lo, y_hi) {
        let _ = writeln!(
            s,
            r##"<line x1="{1}" y1="{0:.1}" x2="{2}" y2="{0:.1}" stroke="#eee"/><text x="{3}" y="{4:.1}" text-anchor="end" fill="#555">{5}</text>"##,
            py(t),
            x0,
            x0 + PANEL_W,
            x0 - 6.0,
            py(t) + 4.0,
            label(t)
        );
    }
    for (c, colour) in curves.iter().zip(COLOURS.iter().cycle()) {
        for (stage, ep, sec) in c.stage_starts() {
            let x = px(if clock { sec / unit } else { ep });
            let _ = writeln!(
                s,
                r##"<line class="stage" x1="{x:.1}" y1="{y0}" x2="{x:.1}" y2="{}" stroke="{colour}" stroke-dasharray="5,4" stroke-opacity="0.7"/><text x="{:.1}" y="{}" fill="{colour}" font-size="10">{stage}</text>"##,
                y0 + PANEL_H,
                x + 3.0,
                y0 + 12.0
            );
        }
    }
    for (c, colour) in curves.iter().zip(COLOURS.iter().cycle()) {
        let Some(ys) = &c.series[row] else { continue };
        // One polyline per unbroken run of values (NaN: not recorded).
        let mut runs: Vec<Vec<String>> = vec![Vec::new()];
        for (x, &y) in xs(c).iter().zip(ys) {
            if y.is_finite() {
                runs.last_mut().expect("one run at least").push(format!("{:.1},{:.1}", px(*x), py(y)));
            } else if !runs.last().expect("one run at least").is_empty() {
                runs.push(Vec::new());
            }
        }
        for points in runs.iter().filter(|r| !r.is_empty()) {
            let _ = writeln!(
                s,
                r##"<polyline class="curve" data-curve="{}" points="{}" fill="none" stroke="{colour}" stroke-width="1.5"/>"##,
                escape(&c.name),
                points.join(" ")
            );
        }
    }
    s.push_str("</g>\n");
}

#[cfg(test)]
mod tests {
    use super::*;

    const NEW: &str = "episodes,stage,updates,env_steps,success_rate,mean_len,loss,q_mean,seconds,collisions\n\
        50,1,10,1000,0.2,200,0.5,-1,30,0\n100,1,20,2000,0.5,150,0.4,-0.9,60,0\n\
        150,2,30,3000,0.1,250,0.6,-1.2,90,12.5\n200,3,40,4000,0.3,240,9,-2,120,4\n";

    #[test]
    fn curves_parse_by_header_and_old_rows_lack_only_the_new_column() {
        let c = Curve::parse(NEW, "a".into()).unwrap();
        assert_eq!(c.episodes, [50.0, 100.0, 150.0, 200.0]);
        assert_eq!(c.stages, [1, 1, 2, 3]);
        assert_eq!(c.series[1].as_ref().unwrap(), &[0.0, 0.0, 12.5, 4.0]);
        assert_eq!(c.stage_starts(), [(2, 100.0, 60.0), (3, 150.0, 90.0)]);
        // A file from before `collisions`: that panel is absent.
        let old = "episodes,stage,updates,env_steps,success_rate,mean_len,loss,q_mean,seconds\n50,1,1,1,0.2,2,0.1,-1,3\n";
        let c = Curve::parse(old, "old".into()).unwrap();
        assert!(c.series[1].is_none() && c.series[0].is_some());
        // A resumed one: the new header over old rows one field short.
        let mixed = format!("{}50,1,1,1,0.2,2,0.1,-1,3\n100,1,2,2,0.3,2,0.1,-1,6,1.5\n", NEW.lines().next().unwrap().to_owned() + "\n");
        let c = Curve::parse(&mixed, "mixed".into()).unwrap();
        let ca = c.series[1].as_ref().unwrap();
        assert!(ca[0].is_nan() && ca[1] == 1.5);
    }

    #[test]
    fn a_malformed_curve_says_which_line_and_field() {
        let e = |text: &str| format!("{:#}", Curve::parse(text, "x".into()).unwrap_err());
        assert!(e("").contains("empty"));
        assert!(e("a,b\n1,2\n").contains("no `episodes` column"));
        let bad = NEW.replace("0.4,-0.9", "zz,-0.9");
        assert!(e(&bad).contains("line 3: loss 'zz' is not a number"), "{}", e(&bad));
        assert!(e(&NEW.replace("200,3,", "200,7,")).contains("line 5: stage 7"));
        assert!(e(&format!("{NEW}1,1,1,1,1,1,1,1,1,1,1\n")).contains("line 6: 11 fields, the header has 10"));
        assert!(e(NEW.lines().next().unwrap()).contains("no rows"));
    }

    #[test]
    fn the_svg_has_a_line_per_curve_and_panel_and_marks_the_stages() {
        let a = Curve::parse(NEW, "a".into()).unwrap();
        let b = Curve::parse(&NEW.replace("0.5,150", "0.9,150"), "b & c".into()).unwrap();
        let svg = svg(&[a, b]);
        assert_eq!(svg.matches(r##"class="panel""##).count(), 10);
        assert_eq!(svg.matches(r##"<polyline class="curve" data-curve="a""##).count(), 10);
        assert_eq!(svg.matches(r##"data-curve="b &amp; c""##).count(), 10, "names are escaped");
        // Two stage changes per curve, in each of the ten panels.
        assert_eq!(svg.matches(r##"class="stage""##).count(), 2 * 2 * 10);
        assert_eq!(svg.matches(r##"class="legend""##).count(), 2);
        // The SR panel's fixed 0..1 scale: 0.5 at mid-height of the panel.
        let sr = svg.split(r##"data-panel="SR" data-x="episodes""##).nth(1).unwrap();
        let line = sr.split(r##"data-curve="a" points=""##).nth(1).unwrap().split('"').next().unwrap();
        let ys: Vec<f64> = line.split(' ').map(|p| p.split(',').nth(1).unwrap().parse().unwrap()).collect();
        assert_eq!(ys[1], TOP + PANEL_H / 2.0);
        assert!(!svg.contains("NaN"));
    }
}
