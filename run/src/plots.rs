//! The run folder's SVG plots, drawn with plotters (SVG backend only: no fonts to load, no C
//! code; text is left to the viewer's `sans-serif`).
//!
//! Two reusable pieces: [`time_series`] (several named series over time, with labelled
//! horizontal reference lines) and [`margins`] (the same with the zero line, for b1/b2 plots such
//! as the paper's Fig. 5). [`write_plots`] draws a run's five plots with them.
//!
//! Robustness: non-finite samples are dropped (and break a line rather than join across the gap),
//! ranges always include the reference lines and never collapse to a point, and long series are
//! thinned to a few thousand points per series, keeping each bucket's extremes so that no spike
//! disappears.

use crate::output::RunData;
use mergebed_protocol::VehicleId;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::collections::BTreeMap;
use std::io;
use std::path::Path;

/// One named series of (t, y) points, in drawing order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

impl Series {
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Series {
        Series {
            name: name.into(),
            points,
        }
    }
}

/// A horizontal reference line (a bound, the merging point, zero).
#[derive(Debug, Clone, PartialEq)]
pub struct RefLine {
    pub value: f64,
    pub label: String,
}

impl RefLine {
    pub fn new(value: f64, label: impl Into<String>) -> RefLine {
        RefLine {
            value,
            label: label.into(),
        }
    }
}

/// How a chart draws its series.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Style {
    Lines,
    Dots,
}

/// One chart: what [`draw`] needs.
struct Chart<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
    series: &'a [Series],
    refs: &'a [RefLine],
    style: Style,
}

const WIDTH: u32 = 900;
const HEIGHT: u32 = 520;
/// Height of each chart of a stacked document.
const STACK_HEIGHT: u32 = 380;
/// Points kept per series at most (see [`thin`]).
const MAX_POINTS: usize = 3000;
/// Fraction of the span added on each side of the data.
const PAD: f64 = 0.05;
/// Tableau 10, distinguishable on white and in print.
const PALETTE: [(u8, u8, u8); 10] = [
    (0x1f, 0x77, 0xb4),
    (0xff, 0x7f, 0x0e),
    (0x2c, 0xa0, 0x2c),
    (0xd6, 0x27, 0x28),
    (0x94, 0x67, 0xbd),
    (0x8c, 0x56, 0x4b),
    (0xe3, 0x77, 0xc2),
    (0x7f, 0x7f, 0x7f),
    (0xbc, 0xbd, 0x22),
    (0x17, 0xbe, 0xcf),
];
const REF_COLOR: RGBColor = RGBColor(0x44, 0x44, 0x44);
/// Legends longer than this would cover the data: the rest are summarized in one entry.
const MAX_LEGEND: usize = 12;

fn color(i: usize) -> RGBColor {
    let (r, g, b) = PALETTE[i % PALETTE.len()];
    RGBColor(r, g, b)
}

/// Several named series over time with labelled horizontal reference lines, as one SVG document.
pub fn time_series(title: &str, y_label: &str, series: &[Series], refs: &[RefLine]) -> String {
    document((WIDTH, HEIGHT), |root| {
        draw(
            root,
            &Chart {
                title,
                x_label: "time (s)",
                y_label,
                series,
                refs,
                style: Style::Lines,
            },
        )
    })
}

/// Several named curves of y against any x (a sweep's figures against the swept value).
pub fn curves(title: &str, x_label: &str, y_label: &str, series: &[Series]) -> String {
    document((WIDTH, HEIGHT), |area| {
        draw(
            area,
            &Chart {
                title,
                x_label,
                y_label,
                series,
                refs: &[],
                style: Style::Lines,
            },
        )
    })
}

/// Margins over time (b1, b2, or several of either, e.g. event-triggered against time-driven,
/// true against measured): [`time_series`] with the zero line, where a margin turns unsafe.
pub fn margins(title: &str, y_label: &str, series: &[Series]) -> String {
    time_series(title, y_label, series, &[RefLine::new(0.0, "0")])
}

/// Draws into an SVG string; a drawing error (none is expected with the string backend) leaves
/// a document that says so instead of a broken file.
fn document(
    size: (u32, u32),
    paint: impl FnOnce(&DrawingArea<SVGBackend, Shift>) -> Result<(), String>,
) -> String {
    let mut svg = String::new();
    let result = {
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        root.fill(&WHITE)
            .map_err(|e| e.to_string())
            .and_then(|_| paint(&root))
            .and_then(|_| root.present().map_err(|e| e.to_string()))
    };
    match result {
        Ok(()) => svg,
        Err(e) => format!(
            "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{}\" height=\"{}\"><text x=\"10\" y=\"20\">plot failed: {}</text></svg>\n",
            size.0,
            size.1,
            e.replace('<', "&lt;").replace('&', "&amp;")
        ),
    }
}

/// The finite runs of a series: a non-finite point ends one line and starts the next.
fn segments(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = vec![Vec::new()];
    for &(x, y) in points {
        if x.is_finite() && y.is_finite() {
            out.last_mut().expect("never empty").push((x, y));
        } else if !out.last().expect("never empty").is_empty() {
            out.push(Vec::new());
        }
    }
    out.retain(|s| !s.is_empty());
    out
}

/// At most about [`MAX_POINTS`] points: the series is cut into buckets and each keeps its
/// first, lowest and highest point (in their order), so spikes survive.
fn thin(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    if points.len() <= MAX_POINTS {
        return points.to_vec();
    }
    let buckets = MAX_POINTS / 3;
    let size = points.len().div_ceil(buckets);
    let mut out = Vec::with_capacity(MAX_POINTS + 1);
    for chunk in points.chunks(size) {
        let lo = (0..chunk.len())
            .min_by(|a, b| chunk[*a].1.total_cmp(&chunk[*b].1))
            .expect("chunks are never empty");
        let hi = (0..chunk.len())
            .max_by(|a, b| chunk[*a].1.total_cmp(&chunk[*b].1))
            .expect("chunks are never empty");
        let mut picks = vec![0, lo, hi];
        picks.sort_unstable();
        picks.dedup();
        out.extend(picks.into_iter().map(|i| chunk[i]));
    }
    if let Some(last) = points.last() {
        if out.last() != Some(last) {
            out.push(*last);
        }
    }
    out
}

/// A range that contains every value and is never empty.
fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    let span = hi - lo;
    if span <= f64::EPSILON * lo.abs().max(1.0) {
        let w = (lo.abs() * 0.1).max(0.5);
        return (lo - w, hi + w);
    }
    (lo - PAD * span, hi + PAD * span)
}

/// A series' finite runs, with the series' index.
type Parts = Vec<(usize, Vec<Vec<(f64, f64)>>)>;

fn draw(area: &DrawingArea<SVGBackend, Shift>, c: &Chart) -> Result<(), String> {
    let err = |e: DrawingAreaErrorKind<_>| e.to_string();
    let parts: Parts = c
        .series
        .iter()
        .enumerate()
        .map(|(i, s)| (i, segments(&s.points)))
        .collect();
    let all = || parts.iter().flat_map(|(_, segs)| segs.iter().flatten());
    let (t0, t1) = range(all().map(|p| p.0));
    let (y0, y1) = range(
        all()
            .map(|p| p.1)
            .chain(c.refs.iter().map(|r| r.value).filter(|v| v.is_finite())),
    );
    let mut chart = ChartBuilder::on(area)
        .caption(c.title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(64)
        .build_cartesian_2d(t0..t1, y0..y1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(c.x_label)
        .y_desc(c.y_label)
        .light_line_style(RGBColor(0xee, 0xee, 0xee))
        .draw()
        .map_err(err)?;
    for r in c.refs.iter().filter(|r| r.value.is_finite()) {
        chart
            .draw_series(DashedLineSeries::new(
                [(t0, r.value), (t1, r.value)],
                6,
                4,
                REF_COLOR.stroke_width(1),
            ))
            .map_err(err)?;
        chart
            .draw_series(std::iter::once(Text::new(
                r.label.clone(),
                (t0 + (t1 - t0) * 0.005, r.value),
                ("sans-serif", 12).into_font().color(&REF_COLOR),
            )))
            .map_err(err)?;
    }
    let legend = parts.len() <= MAX_LEGEND;
    for (i, segs) in &parts {
        let colour = color(*i);
        let name = c.series[*i].name.clone();
        let mut labelled = false;
        for seg in segs {
            let pts = thin(seg);
            let drawn = match c.style {
                Style::Lines => chart
                    .draw_series(LineSeries::new(pts, colour.stroke_width(2)))
                    .map_err(err)?,
                Style::Dots => chart
                    .draw_series(pts.into_iter().map(|p| Circle::new(p, 3, colour.filled())))
                    .map_err(err)?,
            };
            if legend && !labelled {
                labelled = true;
                let style = c.style;
                drawn.label(name.clone()).legend(
                    move |(x, y)| -> DynElement<SVGBackend, (i32, i32)> {
                        match style {
                            Style::Lines => {
                                PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(3))
                                    .into_dyn()
                            }
                            Style::Dots => Circle::new((x + 9, y), 3, colour.filled()).into_dyn(),
                        }
                    },
                );
            }
        }
    }
    if legend && !parts.is_empty() {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 12))
            .draw()
            .map_err(err)?;
    }
    Ok(())
}

/// Several charts one above the other in one SVG document.
fn stacked(charts: &[Chart]) -> String {
    let n = charts.len().max(1) as u32;
    document((WIDTH, STACK_HEIGHT * n), |root| {
        let areas = root.split_evenly((n as usize, 1));
        for (area, c) in areas.iter().zip(charts) {
            draw(area, c)?;
        }
        Ok(())
    })
}

fn by_vehicle(
    rows: &[crate::output::SampleRow],
    f: impl Fn(&crate::output::SampleRow) -> Option<(f64, f64)>,
) -> Vec<Series> {
    let mut map: BTreeMap<VehicleId, Vec<(f64, f64)>> = BTreeMap::new();
    for r in rows {
        if let Some(p) = f(r) {
            map.entry(r.vehicle).or_default().push(p);
        }
    }
    map.into_iter()
        .map(|(v, points)| Series::new(format!("CAV {v}"), points))
        .collect()
}

/// The run's five plots: b1 and b2 over time (with zero), position (with the merging point),
/// speed and control (with their bounds) stacked, and the QP solves (events) over time.
pub fn write_plots(dir: &Path, data: &RunData) -> io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let r = &data.report;
    let p = &r.params;
    let rows = &data.samples;
    let title = |what: &str| {
        format!(
            "{what} ({}, {}, {})",
            r.scenario,
            r.mode.name(),
            r.clock.name()
        )
    };
    let rear = by_vehicle(rows, |s| s.b_rear.map(|b| (s.t, b)));
    std::fs::write(
        dir.join("b_rear.svg"),
        margins(&title("rear-end margin b1, true"), "b1 (m)", &rear),
    )?;
    let merge = by_vehicle(rows, |s| s.b_merge.map(|b| (s.t, b)));
    std::fs::write(
        dir.join("b_merge.svg"),
        margins(&title("merging margin b2, true"), "b2 (m)", &merge),
    )?;
    let position = by_vehicle(rows, |s| Some((s.t, s.x)));
    std::fs::write(
        dir.join("position.svg"),
        time_series(
            &title("position"),
            "x (m)",
            &position,
            &[RefLine::new(p.road.length, "merging point")],
        ),
    )?;
    let speed = by_vehicle(rows, |s| Some((s.t, s.v)));
    let control = by_vehicle(rows, |s| Some((s.t, s.u)));
    let (speed_title, control_title) = (title("speed"), title("control"));
    let speed_refs = [
        RefLine::new(p.limits.v_max, "v_max"),
        RefLine::new(p.limits.v_min, "v_min"),
    ];
    let control_refs = [
        RefLine::new(p.limits.u_max, "u_max"),
        RefLine::new(p.limits.u_min, "u_min"),
    ];
    std::fs::write(
        dir.join("speed_control.svg"),
        stacked(&[
            Chart {
                title: &speed_title,
                x_label: "time (s)",
                y_label: "v (m/s)",
                series: &speed,
                refs: &speed_refs,
                style: Style::Lines,
            },
            Chart {
                title: &control_title,
                x_label: "time (s)",
                y_label: "u (m/s^2)",
                series: &control,
                refs: &control_refs,
                style: Style::Lines,
            },
        ]),
    )?;
    let mut events: BTreeMap<VehicleId, Vec<(f64, f64)>> = BTreeMap::new();
    for (t, v) in &data.reports {
        events.entry(*v).or_default().push((*t, *v as f64));
    }
    let events: Vec<Series> = events
        .into_iter()
        .map(|(v, points)| Series::new(format!("CAV {v}"), points))
        .collect();
    let events_title = title("QP solves (events) over time");
    std::fs::write(
        dir.join("events.svg"),
        document((WIDTH, HEIGHT), |root| {
            draw(
                root,
                &Chart {
                    title: &events_title,
                    x_label: "time (s)",
                    y_label: "vehicle",
                    series: &events,
                    refs: &[],
                    style: Style::Dots,
                },
            )
        }),
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degenerate_inputs_still_make_a_plot() {
        for series in [
            vec![],
            vec![Series::new("empty", vec![])],
            vec![Series::new("one", vec![(1.0, 2.0)])],
            vec![Series::new("flat", vec![(0.0, 3.0), (1.0, 3.0)])],
            vec![Series::new(
                "gaps",
                vec![
                    (0.0, 1.0),
                    (f64::NAN, 2.0),
                    (2.0, f64::INFINITY),
                    (3.0, 0.5),
                ],
            )],
        ] {
            let svg = margins("t", "y", &series);
            assert!(svg.starts_with("<svg"), "{svg}");
            assert!(!svg.contains("NaN") && !svg.contains("inf"), "{svg}");
            assert!(!svg.contains("plot failed"), "{svg}");
        }
    }

    #[test]
    fn gaps_break_lines_and_spikes_survive_thinning() {
        let segs = segments(&[(0.0, 1.0), (1.0, f64::NAN), (2.0, 1.0), (3.0, 2.0)]);
        assert_eq!(segs, vec![vec![(0.0, 1.0)], vec![(2.0, 1.0), (3.0, 2.0)]]);
        let mut long: Vec<(f64, f64)> = (0..100_000).map(|i| (i as f64, 0.0)).collect();
        long[54_321].1 = 9.0;
        long[7_777].1 = -4.0;
        let t = thin(&long);
        assert!(t.len() <= MAX_POINTS + 1, "{}", t.len());
        assert!(t.contains(&(54_321.0, 9.0)) && t.contains(&(7_777.0, -4.0)));
        assert_eq!(t.first(), long.first());
        assert_eq!(t.last(), long.last());
        assert!(t.windows(2).all(|w| w[0].0 < w[1].0));
    }

    #[test]
    fn series_names_and_reference_labels_are_in_the_document() {
        let svg = time_series(
            "x",
            "x (m)",
            &[
                Series::new("event-triggered b2", vec![(0.0, 1.0), (1.0, -0.5)]),
                Series::new("time-driven b2", vec![(0.0, 2.0), (1.0, 0.5)]),
            ],
            &[RefLine::new(3.04, "merging point")],
        );
        for text in ["event-triggered b2", "time-driven b2", "merging point"] {
            assert!(svg.contains(text), "{text} missing");
        }
    }
}
