//! The report's figures as PNG (plotters' bitmap backend): a grid of
//! panels, each a set of lines over a shared x axis, with optional error
//! whiskers and a legend. Text needs a TrueType font, read once at run time
//! from the system (Debian's fonts-dejavu-core, which `scripts/setup.sh`
//! installs) or from `CUSGAIL_FONT`.

use anyhow::{Context, Result, bail};
use plotters::coord::ranged1d::ValueFormatter;
use plotters::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// Where a sans-serif TrueType font is looked for, after `CUSGAIL_FONT`.
const FONT_PATHS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

const FONT: &str = "sans-serif";

/// Registers the font the figures are drawn with (once per process).
pub fn load_font() -> Result<()> {
    static LOADED: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    LOADED
        .get_or_init(|| {
            let candidates: Vec<PathBuf> = std::env::var_os("CUSGAIL_FONT")
                .map(PathBuf::from)
                .into_iter()
                .chain(FONT_PATHS.iter().map(PathBuf::from))
                .collect();
            let path = candidates.iter().find(|p| p.is_file()).ok_or_else(|| {
                format!(
                    "no TrueType font for the report's figures: install Debian's fonts-dejavu-core \
                     (scripts/setup.sh does) or set CUSGAIL_FONT to a .ttf file (looked for {})",
                    candidates.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
                )
            })?;
            let bytes = std::fs::read(path).map_err(|e| format!("reading {}: {e}", path.display()))?;
            // plotters keeps fonts for the life of the process.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font(FONT, FontStyle::Normal, bytes)
                .map_err(|_| format!("{}: not a TrueType font", path.display()))
        })
        .clone()
        .map_err(anyhow::Error::msg)
}

/// One line of a panel.
pub struct Line {
    /// Its legend entry (none: a thin line left out of the legend).
    pub label: Option<String>,
    /// Index into the palette, so a method keeps its colour in every panel.
    pub colour: usize,
    pub points: Vec<(f64, f64)>,
    /// (x, low, high) whiskers, e.g. a 95 % confidence interval.
    pub whiskers: Vec<(f64, f64, f64)>,
}

pub struct Panel {
    pub title: String,
    pub lines: Vec<Line>,
}

/// The x axis every panel of a figure shares.
pub struct Axis {
    pub label: String,
    /// Logarithmic (agent counts 1 to 100), else linear (iterations).
    pub log: bool,
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

const PANEL_WIDTH: u32 = 520;
const PANEL_HEIGHT: u32 = 380;

/// Draws `panels` in rows of `columns` into the PNG `path`.
pub fn draw(path: &Path, title: &str, axis: &Axis, panels: &[Panel], columns: usize) -> Result<()> {
    load_font()?;
    if panels.is_empty() {
        bail!("{}: no panel to draw", path.display());
    }
    let columns = columns.clamp(1, panels.len());
    let rows = panels.len().div_ceil(columns);
    let size = (PANEL_WIDTH * columns as u32, PANEL_HEIGHT * rows as u32 + 50);
    let root = BitMapBackend::new(path, size).into_drawing_area();
    let failed = |e: &dyn std::fmt::Display| anyhow::anyhow!("drawing {}: {e}", path.display());
    root.fill(&WHITE).map_err(|e| failed(&e))?;
    let (top, body) = root.split_vertically(50);
    top.titled(title, (FONT, 26)).map_err(|e| failed(&e))?;
    let areas = body.split_evenly((rows, columns));
    for (area, panel) in areas.iter().zip(panels) {
        draw_panel(area, axis, panel).map_err(|e| failed(&e))?;
    }
    root.present().map_err(|e| failed(&e)).with_context(|| format!("writing {}", path.display()))
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// plotters' errors borrow the drawing area; the report needs only their text.
fn text(error: impl std::fmt::Display) -> String {
    error.to_string()
}

fn draw_panel(area: &Area<'_>, axis: &Axis, panel: &Panel) -> std::result::Result<(), String> {
    let xs = panel.lines.iter().flat_map(|l| l.points.iter().map(|p| p.0));
    let ys =
        panel.lines.iter().flat_map(|l| l.points.iter().map(|p| p.1).chain(l.whiskers.iter().flat_map(|w| [w.1, w.2])));
    let (x_low, x_high) = range(xs, axis.log);
    let (y_low, y_high) = range(ys, false);
    if axis.log {
        chart(area, (x_low..x_high).log_scale(), y_low..y_high, axis, panel)
    } else {
        chart(area, x_low..x_high, y_low..y_high, axis, panel)
    }
}

/// One panel's chart over the x coordinate `x` (linear or logarithmic).
fn chart<X>(
    area: &Area<'_>,
    x: X,
    y: std::ops::Range<f64>,
    axis: &Axis,
    panel: &Panel,
) -> std::result::Result<(), String>
where
    X: plotters::coord::ranged1d::AsRangedCoord<Value = f64>,
    X::CoordDescType: ValueFormatter<f64>,
{
    let mut chart = ChartBuilder::on(area)
        .caption(&panel.title, (FONT, 20))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(x, y)
        .map_err(text)?;
    // Agent counts and iterations are whole numbers. On a log axis plotters
    // puts a key point at every whole number, whose labels run into each
    // other towards the end of a decade: only 1, 2 and 5 of each are labelled.
    let label = |x: &f64| if axis.log && !one_two_or_five(*x) { String::new() } else { format!("{x:.0}") };
    let mut mesh = chart.configure_mesh();
    mesh.x_desc(&axis.label).x_label_formatter(&label).label_style((FONT, 14)).axis_desc_style((FONT, 15));
    if axis.log {
        // Nor the light lines between those key points, which blacken the decade's end.
        mesh.x_max_light_lines(0);
    }
    mesh.draw().map_err(text)?;
    draw_lines(&mut chart, panel)
}

/// Whether `x` is 1, 2 or 5 times a power of ten.
fn one_two_or_five(x: f64) -> bool {
    if x <= 0.0 {
        return false;
    }
    let mantissa = x / 10f64.powf(x.log10().floor());
    [1.0, 2.0, 5.0].iter().any(|m| (mantissa - m).abs() < 1e-6)
}

fn draw_lines<'a, X>(
    chart: &mut ChartContext<'a, BitMapBackend<'a>, Cartesian2d<X, plotters::coord::types::RangedCoordf64>>,
    panel: &Panel,
) -> std::result::Result<(), String>
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let mut labelled = false;
    for line in &panel.lines {
        let colour = PALETTE[line.colour % PALETTE.len()];
        let style = if line.label.is_some() { colour.stroke_width(2) } else { colour.mix(0.3).stroke_width(1) };
        let series = chart.draw_series(LineSeries::new(line.points.iter().copied(), style)).map_err(text)?;
        if let Some(label) = &line.label {
            labelled = true;
            series.label(label).legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], colour.stroke_width(2)));
            if line.points.len() <= 12 {
                chart.draw_series(line.points.iter().map(|&p| Circle::new(p, 3, colour.filled()))).map_err(text)?;
            }
        }
        for &(x, low, high) in &line.whiskers {
            chart
                .draw_series(std::iter::once(PathElement::new([(x, low), (x, high)], colour.stroke_width(1))))
                .map_err(text)?;
        }
    }
    if labelled {
        chart
            .configure_series_labels()
            .label_font((FONT, 13))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK.mix(0.3))
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(text)?;
    }
    Ok(())
}

/// A value range with a margin; a log axis keeps to positive values.
fn range(values: impl Iterator<Item = f64>, log: bool) -> (f64, f64) {
    let (mut low, mut high) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite() && (!log || *v > 0.0)) {
        low = low.min(v);
        high = high.max(v);
    }
    if !low.is_finite() {
        return if log { (1.0, 10.0) } else { (0.0, 1.0) };
    }
    if log {
        return (low / 1.3, high * 1.3);
    }
    let margin = if high > low { (high - low) * 0.08 } else { low.abs().max(1.0) * 0.1 };
    (low - margin, high + margin)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_log_axis_labels_one_two_and_five_of_each_decade() {
        let labelled: Vec<u32> = (1..=100).filter(|&x| one_two_or_five(x as f64)).collect();
        assert_eq!(labelled, vec![1, 2, 5, 10, 20, 50, 100]);
    }

    #[test]
    fn a_figure_of_two_panels_is_a_png_of_their_size() {
        if load_font().is_err() {
            eprintln!("skipped: no font installed");
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("figure.png");
        let line = |label: &str, colour, slope: f64| Line {
            label: Some(label.into()),
            colour,
            points: [1.0, 5.0, 10.0, 50.0].iter().map(|&x| (x, slope * x)).collect(),
            whiskers: vec![(5.0, 4.0 * slope, 6.0 * slope)],
        };
        let panels = [
            Panel { title: "CR".into(), lines: vec![line("BC", 0, 0.01), line("GAIL", 1, 0.005)] },
            Panel { title: "TSR".into(), lines: vec![line("BC", 0, -0.01)] },
        ];
        draw(&path, "Figure", &Axis { label: "agents".into(), log: true }, &panels, 2).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        // IHDR: width and height, big-endian, at bytes 16..24.
        let width = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let height = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        assert_eq!((width, height), (2 * PANEL_WIDTH, PANEL_HEIGHT + 50));
    }

    #[test]
    fn ranges_have_margins_and_survive_empty_or_flat_data() {
        assert_eq!(range([].into_iter(), false), (0.0, 1.0));
        let (low, high) = range([2.0, 2.0].into_iter(), false);
        assert!(low < 2.0 && high > 2.0);
        let (low, _) = range([0.0, 1.0, 100.0].into_iter(), true);
        assert!(low > 0.0, "a log axis starts above 0");
    }
}
