//! PNG pictures: line plots (plotters, with an embedded DejaVu Sans so that no system font is needed), the
//! eigenvalue plane and image strips. Used by `eval` and by `train` (training curves).

use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

const FONT: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");
// matplotlib's tab10, so that up to ten lines stay apart.
const COLORS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(127, 127, 127),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

fn register_font() {
    static DONE: OnceLock<()> = OnceLock::new();
    DONE.get_or_init(|| {
        // The font is compiled in and known to parse; a failure would only lose the labels.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Runs `draw` on a white `w`×`h` bitmap and writes it as PNG, atomically.
fn render<F>(path: &Path, (w, h): (u32, u32), draw: F) -> std::io::Result<()>
where
    F: for<'a> FnOnce(&Area<'a>) -> Result<(), Box<dyn std::error::Error + 'a>>,
{
    register_font();
    let mut buffer = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        draw(&root)
            .and_then(|()| Ok(root.present()?))
            .map_err(|e| std::io::Error::other(e.to_string()))?;
    }
    let img = image::RgbImage::from_raw(w, h, buffer).expect("buffer size");
    crate::imageio::save_png_atomic(&image::DynamicImage::ImageRgb8(img), path)
}

/// One named line of a plot: (x, y) points; non-finite y (and y ≤ 0 on a log axis) are left out.
pub struct Line {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// Titles and scale of a line plot.
pub struct Axes<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    /// Logarithmic y axis with the legend top right, for falling losses over training; otherwise
    /// linear from 0 (or the lowest value, if negative) with the legend top left, for errors that
    /// grow with the prediction step.
    pub log_y: bool,
}

/// One line per series over prediction steps 1..=len; written atomically as PNG.
pub fn line_plot(
    path: &Path,
    title: &str,
    y_label: &str,
    series: &[(String, Vec<f64>)],
) -> std::io::Result<()> {
    let lines: Vec<Line> = series
        .iter()
        .map(|(name, ys)| Line {
            name: name.clone(),
            points: ys
                .iter()
                .enumerate()
                .map(|(k, y)| ((k + 1) as f64, *y))
                .collect(),
        })
        .collect();
    let axes = Axes {
        title,
        x_label: "prediction step",
        y_label,
        log_y: false,
    };
    lines_plot(path, &axes, &lines)
}

/// Lines over a common x axis; written atomically as PNG.
pub fn lines_plot(path: &Path, axes: &Axes, lines: &[Line]) -> std::io::Result<()> {
    let drawn = |y: f64| y.is_finite() && (!axes.log_y || y > 0.0);
    let lines: Vec<(&str, Vec<(f64, f64)>)> = lines
        .iter()
        .map(|l| {
            let kept = l.points.iter().copied().filter(|p| drawn(p.1)).collect();
            (l.name.as_str(), kept)
        })
        .collect();
    let all = || lines.iter().flat_map(|l| l.1.iter().copied());
    let (x0, x1) = all().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
        (lo.min(p.0), hi.max(p.0))
    });
    let (x0, x1) = if x0 < x1 { (x0, x1) } else { (0.0, 1.0) };
    let ymax = all().map(|p| p.1).fold(0.0f64, f64::max).max(1e-9);
    let ymin = all().map(|p| p.1).fold(ymax, f64::min);
    render(path, (900, 520), |root| {
        // The same drawing on a linear or a log y axis (two coordinate types).
        macro_rules! draw_on {
            ($y_range:expr) => {{
                let mut chart = ChartBuilder::on(root)
                    .caption(axes.title, ("sans-serif", 22))
                    .margin(14)
                    .x_label_area_size(42)
                    .y_label_area_size(72)
                    .build_cartesian_2d(x0..x1, $y_range)?;
                chart
                    .configure_mesh()
                    .x_desc(axes.x_label)
                    .y_desc(axes.y_label)
                    .x_label_formatter(&|x| format!("{x}"))
                    .y_label_formatter(&|y| tick_label(*y))
                    .light_line_style(RGBColor(238, 238, 238))
                    .label_style(("sans-serif", 14))
                    .draw()?;
                for (i, (name, points)) in lines.iter().enumerate() {
                    let color = COLORS[i % COLORS.len()];
                    chart
                        .draw_series(LineSeries::new(points.clone(), color.stroke_width(2)))?
                        .label(*name)
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(2))
                        });
                }
                chart
                    .configure_series_labels()
                    .position(if axes.log_y {
                        SeriesLabelPosition::UpperRight
                    } else {
                        SeriesLabelPosition::UpperLeft
                    })
                    .label_font(("sans-serif", 15))
                    .background_style(WHITE.mix(0.85))
                    .border_style(BLACK)
                    .draw()?;
            }};
        }
        if axes.log_y {
            draw_on!((ymin / 1.25..ymax * 1.25).log_scale())
        } else {
            draw_on!(ymin.min(0.0) * 1.05..ymax * 1.05)
        }
        Ok(())
    })
}

/// A y tick: four significant digits at most, scientific below 1e-3 (loss axes), trailing zeros cut.
fn tick_label(y: f64) -> String {
    // Ticks computed as sums of steps land at ±1e-16 for zero.
    if y.abs() < 1e-12 {
        return "0".into();
    }
    if y.abs() < 1e-3 {
        return format!("{y:.1e}");
    }
    let fixed = format!("{y:.4}");
    let trimmed = fixed.trim_end_matches('0').trim_end_matches('.');
    if trimmed == "-0" {
        "0".into()
    } else {
        trimmed.into()
    }
}

/// The eigenvalues of A in the complex plane with the unit circle (|λ| = 1: neither growth nor decay).
pub fn eigenvalue_plot(
    path: &Path,
    title: &str,
    eigenvalues: &[(f64, f64)],
) -> std::io::Result<()> {
    let reach = eigenvalues
        .iter()
        .map(|(re, im)| re.abs().max(im.abs()))
        .fold(1.0f64, f64::max)
        * 1.1;
    render(path, (560, 560), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, ("sans-serif", 20))
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(52)
            .build_cartesian_2d(-reach..reach, -reach..reach)?;
        chart
            .configure_mesh()
            .x_desc("Re λ")
            .y_desc("Im λ")
            .label_style(("sans-serif", 14))
            .draw()?;
        let circle: Vec<(f64, f64)> = (0..=360)
            .map(|d| (d as f64).to_radians())
            .map(|t| (t.cos(), t.sin()))
            .collect();
        chart.draw_series(LineSeries::new(circle, COLORS[5].stroke_width(1)))?;
        chart.draw_series(
            eigenvalues
                .iter()
                .map(|&(re, im)| Circle::new((re, im), 4, COLORS[0].filled())),
        )?;
        Ok(())
    })
}

/// Rows of equally sized grayscale frames (values in [0, 1]) with a gap, scaled up `zoom` times.
pub fn strip(
    path: &Path,
    rows: &[Vec<Vec<f32>>],
    height: usize,
    width: usize,
    zoom: usize,
) -> std::io::Result<()> {
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0);
    let gap = 3;
    let (cw, ch) = (width * zoom + gap, height * zoom + gap);
    let mut sheet = image::GrayImage::from_pixel(
        (cols * cw + gap) as u32,
        (rows.len() * ch + gap) as u32,
        image::Luma([90]),
    );
    for (r, row) in rows.iter().enumerate() {
        for (c, frame) in row.iter().enumerate() {
            for y in 0..height * zoom {
                for x in 0..width * zoom {
                    let v = frame[(y / zoom) * width + x / zoom];
                    sheet.put_pixel(
                        (gap + c * cw + x) as u32,
                        (gap + r * ch + y) as u32,
                        image::Luma([(v.clamp(0.0, 1.0) * 255.0).round() as u8]),
                    );
                }
            }
        }
    }
    crate::imageio::save_png_atomic(&image::DynamicImage::ImageLuma8(sheet), path)
}
