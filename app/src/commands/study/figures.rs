//! The study's figures (plotters): success per arm with std bars and the paper's number, and
//! each arm's episodes by outcome stacked (the paper's failure-analysis figure).

use super::report::{Row, CLASSES};
use anyhow::{Context, Result};
use plotters::coord::ranged1d::{SegmentValue, SegmentedCoord};
use plotters::coord::types::{RangedCoordf64, RangedCoordi32};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;

const FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";
const HEIGHT: u32 = 540;

/// 960 px wide, wider where many arms would crowd their labels (~130 px per arm).
fn size(rows: &[Row]) -> (u32, u32) {
    ((120 + 130 * rows.len() as u32).max(960), HEIGHT)
}

/// Plotters draws text with a font it is given: Debian's DejaVu Sans (fonts-dejavu-core,
/// installed by scripts/setup.sh).
fn register_font() -> Result<()> {
    static DONE: std::sync::OnceLock<std::result::Result<(), String>> = std::sync::OnceLock::new();
    DONE.get_or_init(|| {
        let bytes = std::fs::read(FONT).map_err(|e| {
            format!("cannot read the font {FONT} ({e}): apt-get install fonts-dejavu-core (scripts/setup.sh does)")
        })?;
        plotters::style::register_font("sans-serif", FontStyle::Normal, Box::leak(bytes.into_boxed_slice()))
            .map_err(|_| format!("{FONT} is not a usable TrueType font"))
    })
    .clone()
    .map_err(anyhow::Error::msg)
}

/// Draws the success figure to `success_png` and the taxonomy figure to `taxonomy_png`.
pub fn write(name: &str, rows: &[Row], success_png: &Path, taxonomy_png: &Path) -> Result<()> {
    register_font()?;
    let staged = |path: &Path, draw: &dyn Fn(&Path) -> Result<()>| {
        // The bitmap backend writes by extension: stage under a name that keeps `.png`.
        crate::files::write_atomic(path, |tmp| {
            let png = tmp.with_extension("png");
            draw(&png)?;
            std::fs::rename(&png, tmp)?;
            Ok(())
        })
        .with_context(|| format!("cannot draw {}", path.display()))
    };
    staged(success_png, &|p| success(name, rows, p))?;
    staged(taxonomy_png, &|p| taxonomy(name, rows, p))
}

fn title(name: &str, what: &str) -> String {
    format!("{name}: {what}")
}

/// The caption's font size: 24 px, smaller for a long plan name, so the title fits the width
/// (DejaVu Sans averages ~0.55 em per character; the longer of the two titles is 22 more).
fn title_size(name: &str, width: u32) -> u32 {
    let chars = name.chars().count() as u32 + 22;
    (width - 60).div_euclid(chars * 11 / 20).clamp(12, 24)
}

type Columns<'a, 'b> = ChartContext<
    'a,
    BitMapBackend<'b>,
    Cartesian2d<SegmentedCoord<RangedCoordi32>, RangedCoordf64>,
>;

/// Each arm's name under its column, wrapped to the column's width (`wrap`): plotters' axis
/// labels are one line, and a joined report's names ("3d-oracle s0 3×100 (retrained)") are
/// wider than a column.
fn draw_labels(
    root: &DrawingArea<BitMapBackend<'_>, Shift>,
    chart: &Columns<'_, '_>,
    rows: &[Row],
) -> Result<()> {
    let style =
        TextStyle::from(("sans-serif", 15).into_font()).pos(Pos::new(HPos::Center, VPos::Top));
    let width = |s: &str| root.estimate_text_size(s, &style).map(|(w, _)| w as i32);
    for (i, row) in rows.iter().enumerate() {
        let i = i as i32;
        let (left, y) = chart.backend_coord(&(SegmentValue::Exact(i), 0.0));
        let (right, _) = chart.backend_coord(&(SegmentValue::Exact(i + 1), 0.0));
        let (x, _) = chart.backend_coord(&(SegmentValue::CenterOf(i), 0.0));
        for (k, line) in wrap(&row.arm, right - left - 8, width)?
            .into_iter()
            .enumerate()
        {
            root.draw(&Text::new(line, (x, y + 10 + 17 * k as i32), style.clone()))?;
        }
    }
    Ok(())
}

/// Greedy wrap: as many pieces to a line as fit `max` px, breaking at spaces (dropped) and
/// after hyphens (kept), since study arms are named like "slots-pos-2d-exact-seed1"; a piece
/// wider than `max` gets a line alone.
fn wrap<E>(text: &str, max: i32, width: impl Fn(&str) -> Result<i32, E>) -> Result<Vec<String>, E> {
    let mut lines: Vec<String> = Vec::new();
    for (w, word) in text.split_whitespace().enumerate() {
        for (p, piece) in word.split_inclusive('-').enumerate() {
            let glue = if w > 0 && p == 0 { " " } else { "" };
            match lines.last_mut() {
                Some(line) if width(&format!("{line}{glue}{piece}"))? <= max => {
                    line.push_str(glue);
                    line.push_str(piece);
                }
                _ => lines.push(piece.to_string()),
            }
        }
    }
    Ok(lines)
}

/// "pending" near the foot of each column whose arm has no score yet (above a paper cross at
/// ~1 %), so that an empty column does not read as 0 %.
fn mark_pending<DB: DrawingBackend>(
    chart: &mut ChartContext<'_, DB, Cartesian2d<SegmentedCoord<RangedCoordi32>, RangedCoordf64>>,
    rows: &[Row],
    pending: impl Fn(&Row) -> bool,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let style = TextStyle::from(("sans-serif", 15).into_font())
        .color(&RGBColor(90, 90, 90))
        .pos(Pos::new(HPos::Center, VPos::Bottom));
    chart.draw_series(
        rows.iter()
            .enumerate()
            .filter(|(_, r)| pending(r))
            .map(|(i, _)| {
                Text::new(
                    "pending",
                    (SegmentValue::CenterOf(i as i32), 5.0),
                    style.clone(),
                )
            }),
    )?;
    Ok(())
}

fn success(name: &str, rows: &[Row], path: &Path) -> Result<()> {
    let (width, height) = size(rows);
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE)?;
    // The legend in a strip below, where no bar or cross can be.
    let (plot, strip) = root.split_vertically(HEIGHT - 36);
    let n = rows.len() as i32;
    let mut chart = ChartBuilder::on(&plot)
        .caption(
            title(name, "success per arm"),
            ("sans-serif", title_size(name, width)),
        )
        .margin(16)
        .x_label_area_size(64)
        .y_label_area_size(56)
        .build_cartesian_2d((0..(n - 1).max(0)).into_segmented(), 0f64..100f64)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .light_line_style(WHITE)
        .x_labels(rows.len())
        .x_label_formatter(&|_| String::new())
        .y_desc("success (%), mean ± std over the blocks")
        .label_style(("sans-serif", 15))
        .draw()?;
    let ours = RGBColor(31, 119, 180);
    chart.draw_series(
        rows.iter()
            .enumerate()
            .filter(|(_, r)| r.done)
            .map(|(i, r)| {
                let i = i as i32;
                let mut bar = Rectangle::new(
                    [
                        (SegmentValue::Exact(i), 0.0),
                        (SegmentValue::Exact(i + 1), r.mean),
                    ],
                    ours.mix(0.8).filled(),
                );
                bar.set_margin(0, 0, 18, 18);
                bar
            }),
    )?;
    chart.draw_series(
        rows.iter()
            .enumerate()
            .filter(|(_, r)| r.done)
            .map(|(i, r)| {
                let (lo, hi) = ((r.mean - r.std).max(0.0), (r.mean + r.std).min(100.0));
                PathElement::new(
                    vec![
                        (SegmentValue::CenterOf(i as i32), lo),
                        (SegmentValue::CenterOf(i as i32), hi),
                    ],
                    BLACK.stroke_width(2),
                )
            }),
    )?;
    mark_pending(&mut chart, rows, |r| !r.done)?;
    draw_labels(&root, &chart, rows)?;
    chart.draw_series(rows.iter().enumerate().filter_map(|(i, r)| {
        r.paper_mean.map(|m| {
            Cross::new(
                (SegmentValue::CenterOf(i as i32), m),
                8,
                RED.stroke_width(3),
            )
        })
    }))?;
    strip.draw(&Rectangle::new([(72, 8), (86, 22)], ours.filled()))?;
    strip.draw(&Text::new(
        "slotscope (this machine)",
        (92, 7),
        ("sans-serif", 15),
    ))?;
    strip.draw(&Cross::new((319, 15), 6, RED.stroke_width(3)))?;
    strip.draw(&Text::new(
        "the paper (its analogue)",
        (332, 7),
        ("sans-serif", 15),
    ))?;
    root.present()?;
    Ok(())
}

fn taxonomy(name: &str, rows: &[Row], path: &Path) -> Result<()> {
    let (width, height) = size(rows);
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE)?;
    // The bars fill every column to 100 %: the legend goes in a strip below, not over them.
    let (plot, strip) = root.split_vertically(HEIGHT - 36);
    let n = rows.len() as i32;
    let mut chart = ChartBuilder::on(&plot)
        .caption(
            title(name, "episodes by outcome"),
            ("sans-serif", title_size(name, width)),
        )
        .margin(16)
        .x_label_area_size(64)
        .y_label_area_size(56)
        .build_cartesian_2d((0..(n - 1).max(0)).into_segmented(), 0f64..100f64)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .light_line_style(WHITE)
        .x_labels(rows.len())
        .x_label_formatter(&|_| String::new())
        .y_desc("share of the blocks' episodes (%)")
        .label_style(("sans-serif", 15))
        .draw()?;
    let colors = [
        RGBColor(44, 160, 44),   // success
        RGBColor(127, 127, 127), // Idle
        RGBColor(214, 39, 40),   // No-Grasp
        RGBColor(255, 127, 14),  // Drop
        RGBColor(148, 103, 189), // Near-Miss
        RGBColor(188, 189, 34),  // Unknown
    ];
    let names: Vec<&str> = std::iter::once("Success").chain(CLASSES).collect();
    for (k, name) in names.iter().enumerate() {
        let color = colors[k];
        chart.draw_series(rows.iter().enumerate().filter(|(_, r)| r.episodes > 0).map(
            |(i, r)| {
                let count = |j: usize| match j {
                    0 => r.successes,
                    j => r.failures[CLASSES[j - 1]],
                };
                let share = |j: usize| 100.0 * count(j) as f64 / r.episodes as f64;
                let below: f64 = (0..k).map(share).sum();
                let i = i as i32;
                let mut bar = Rectangle::new(
                    [
                        (SegmentValue::Exact(i), below),
                        (SegmentValue::Exact(i + 1), below + share(k)),
                    ],
                    color.filled(),
                );
                bar.set_margin(0, 0, 18, 18);
                bar
            },
        ))?;
        let x = 72 + 140 * k as i32;
        strip.draw(&Rectangle::new([(x, 8), (x + 14, 22)], color.filled()))?;
        strip.draw(&Text::new(*name, (x + 20, 7), ("sans-serif", 15)))?;
    }
    mark_pending(&mut chart, rows, |r| r.episodes == 0)?;
    draw_labels(&root, &chart, rows)?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The arm pending, or scored 0 % with every episode No-Grasp (red, no grey in its column).
    fn row(done: bool) -> Row {
        let scored = Row::example("dense");
        if done {
            let mut failures = scored.failures.clone();
            failures.insert("No-Grasp".into(), scored.episodes);
            Row { failures, ..scored }
        } else {
            Row {
                done: false,
                success_rates: Vec::new(),
                mean: f64::NAN,
                std: f64::NAN,
                episodes: 0,
                ..scored
            }
        }
    }

    /// Pixels of the mark's grey (antialiased): neutral, between the black labels' cores and
    /// the light grid lines.
    fn grey_pixels(path: &Path) -> usize {
        let img = image::open(path).unwrap().to_rgb8();
        img.pixels()
            .filter(|p| {
                let [r, g, b] = p.0;
                (60..=150).contains(&r) && r.abs_diff(g) < 8 && g.abs_diff(b) < 8
            })
            .count()
    }

    /// A name wider than its column breaks at spaces and hyphens into lines that each fit (a
    /// piece wider than the column stands alone); one that fits stays one line.
    #[test]
    fn long_arm_names_wrap_to_the_column() {
        let width = |s: &str| Ok::<i32, ()>(8 * s.chars().count() as i32);
        let lines = wrap("3d-oracle s0 3×100 (retrained)", 100, width).unwrap();
        assert_eq!(lines, ["3d-oracle s0", "3×100", "(retrained)"]);
        assert_eq!(wrap("slots s1", 100, width).unwrap(), ["slots s1"]);
        assert_eq!(
            wrap("a overlongwordhere b", 40, width).unwrap(),
            ["a", "overlongwordhere", "b"]
        );
        assert_eq!(
            wrap("slots-pos-2d-exact-seed1", 100, width).unwrap(),
            ["slots-pos-", "2d-exact-", "seed1"]
        );
    }

    /// An arm without a score is marked "pending" in both figures, so its empty column does
    /// not read as 0 %: the same arm scored 0 % (no success bar; all No-Grasp) has no mark.
    #[test]
    fn a_pending_arm_is_marked_not_drawn_as_zero() {
        let dir = std::env::temp_dir().join(format!("slotscope-figures-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut grey = Vec::new();
        for done in [false, true] {
            let (s, t) = (
                dir.join(format!("s{done}.png")),
                dir.join(format!("t{done}.png")),
            );
            write("plan", &[row(done)], &s, &t).unwrap();
            grey.push((grey_pixels(&s), grey_pixels(&t)));
        }
        std::fs::remove_dir_all(&dir).ok();
        let ((sp, tp), (sd, td)) = (grey[0], grey[1]);
        assert!(
            sp > sd + 40,
            "success figure: {sp} grey pixels pending, {sd} scored"
        );
        assert!(
            tp > td + 40,
            "taxonomy figure: {tp} grey pixels pending, {td} scored"
        );
    }
}
