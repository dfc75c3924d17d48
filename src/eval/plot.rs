//! PNG line plots (plotters, with an embedded DejaVu Sans so that no system font is needed) and image
//! strips.

use plotters::prelude::*;
use std::path::Path;
use std::sync::OnceLock;

const FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");
const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(127, 127, 127),
];

fn register_font() {
    static DONE: OnceLock<()> = OnceLock::new();
    DONE.get_or_init(|| {
        // The font is compiled in and known to parse; a failure would only lose the labels.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// One line per series over steps 1..=len; written atomically as PNG.
pub fn line_plot(
    path: &Path,
    title: &str,
    y_label: &str,
    series: &[(String, Vec<f64>)],
) -> std::io::Result<()> {
    register_font();
    let (w, h) = (900u32, 520u32);
    let mut buffer = vec![255u8; (w * h * 3) as usize];
    let steps = series.iter().map(|s| s.1.len()).max().unwrap_or(1).max(2);
    let ymax = series
        .iter()
        .flat_map(|s| s.1.iter().copied())
        .filter(|v| v.is_finite())
        .fold(0.0f64, f64::max)
        .max(1e-9)
        * 1.05;
    let mut draw = || -> Result<(), Box<dyn std::error::Error + '_>> {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 22))
            .margin(14)
            .x_label_area_size(42)
            .y_label_area_size(72)
            .build_cartesian_2d(1f64..steps as f64, 0f64..ymax)?;
        chart
            .configure_mesh()
            .x_desc("prediction step")
            .y_desc(y_label)
            .label_style(("sans-serif", 14))
            .draw()?;
        for (i, (name, ys)) in series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            let points: Vec<(f64, f64)> = ys
                .iter()
                .enumerate()
                .filter(|(_, y)| y.is_finite())
                .map(|(k, y)| ((k + 1) as f64, *y))
                .collect();
            chart
                .draw_series(LineSeries::new(points, color.stroke_width(2)))?
                .label(name.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 22, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font(("sans-serif", 15))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()?;
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| std::io::Error::other(e.to_string()))?;
    let img = image::RgbImage::from_raw(w, h, buffer).expect("buffer size");
    crate::imageio::save_png_atomic(&image::DynamicImage::ImageRgb8(img), path)
}

/// The eigenvalues of A in the complex plane with the unit circle (|λ| = 1: neither growth nor decay).
pub fn eigenvalue_plot(
    path: &Path,
    title: &str,
    eigenvalues: &[(f64, f64)],
) -> std::io::Result<()> {
    register_font();
    let (w, h) = (560u32, 560u32);
    let mut buffer = vec![255u8; (w * h * 3) as usize];
    let reach = eigenvalues
        .iter()
        .map(|(re, im)| re.abs().max(im.abs()))
        .fold(1.0f64, f64::max)
        * 1.1;
    let mut draw = || -> Result<(), Box<dyn std::error::Error + '_>> {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(&root)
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
        root.present()?;
        Ok(())
    };
    draw().map_err(|e| std::io::Error::other(e.to_string()))?;
    let img = image::RgbImage::from_raw(w, h, buffer).expect("buffer size");
    crate::imageio::save_png_atomic(&image::DynamicImage::ImageRgb8(img), path)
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
