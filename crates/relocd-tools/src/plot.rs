//! Line charts for reports, drawn by `plotters` into a bitmap and written as PNG through OpenCV:
//! axes with ticks and numbers, axis labels with units, a title and a legend.
//!
//! Text uses DejaVu Sans, embedded in the binary (the `dejavu` crate), so plots look the same on
//! a machine without fonts.

use std::ops::Range;
use std::path::Path;
use std::sync::OnceLock;

use opencv::core::{Mat, Vector};
use opencv::imgcodecs;
use opencv::prelude::*;
use plotters::prelude::*;
pub use plotters::style::RGBColor;

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("plot {file}: {message}")]
    Draw { file: String, message: String },
    #[error("plot {file}: cannot encode or write the PNG")]
    Write {
        file: String,
        #[source]
        source: Option<opencv::Error>,
    },
}

/// Distinct line colours, in order (worlds, series).
pub const PALETTE: [RGBColor; 6] = [
    RGBColor(30, 80, 200),
    RGBColor(40, 160, 40),
    RGBColor(220, 60, 30),
    RGBColor(180, 40, 180),
    RGBColor(200, 170, 20),
    RGBColor(20, 120, 120),
];

/// The `i`-th colour of [`PALETTE`], cycling.
pub fn colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

/// One legend entry: polylines in one colour and width.
#[derive(Clone, Debug)]
pub struct Series {
    pub label: String,
    pub colour: RGBColor,
    pub width_px: u32,
    /// Each inner list is drawn as one connected line; breaks between them stay open.
    pub lines: Vec<Vec<(f64, f64)>>,
}

/// A shaded stretch of the x axis (a kidnap window, say), with its legend entry.
#[derive(Clone, Debug)]
pub struct Band {
    pub label: String,
    pub x: Vec<Range<f64>>,
}

/// What a chart shows and how large it is.
#[derive(Clone, Debug)]
pub struct Chart<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub x_range: Range<f64>,
    pub y_range: Range<f64>,
    pub size_px: (u32, u32),
}

const FONT: &str = "sans-serif";
const BAND_COLOUR: RGBColor = RGBColor(225, 225, 225);

fn register_font() -> Result<(), String> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular())
                .map_err(|_| "the embedded DejaVu Sans font could not be parsed".to_string())
        })
        .clone()
}

/// Draws the chart with `bands` under `series` and writes it to `path` as PNG.
pub fn draw(
    path: &Path,
    chart: &Chart,
    bands: &[Band],
    series: &[Series],
) -> Result<(), PlotError> {
    let file = path.display().to_string();
    let draw_err = |message: String| PlotError::Draw {
        file: file.clone(),
        message,
    };
    register_font().map_err(&draw_err)?;
    let (w, h) = chart.size_px;
    let mut rgb = vec![255u8; w as usize * h as usize * 3];
    render(&mut rgb, chart, bands, series).map_err(draw_err)?;
    write_png(path, w, h, &rgb).map_err(|source| PlotError::Write { file, source })
}

fn render(rgb: &mut [u8], chart: &Chart, bands: &[Band], series: &[Series]) -> Result<(), String> {
    let e = |e: DrawingAreaErrorKind<_>| e.to_string();
    let root = BitMapBackend::with_buffer(rgb, chart.size_px).into_drawing_area();
    root.fill(&WHITE).map_err(e)?;
    let mut c = ChartBuilder::on(&root)
        .caption(chart.title, (FONT, 17))
        .margin(12)
        .x_label_area_size(42)
        .y_label_area_size(62)
        .build_cartesian_2d(chart.x_range.clone(), chart.y_range.clone())
        .map_err(e)?;
    c.configure_mesh()
        .x_desc(chart.x_label)
        .y_desc(chart.y_label)
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 14))
        .light_line_style(RGBColor(240, 240, 240))
        .draw()
        .map_err(e)?;
    let (y0, y1) = (chart.y_range.start, chart.y_range.end);
    for band in bands {
        c.draw_series(
            band.x
                .iter()
                .map(|x| Rectangle::new([(x.start, y0), (x.end, y1)], BAND_COLOUR.filled())),
        )
        .map_err(e)?
        .label(band.label.as_str())
        .legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 18, y + 5)], BAND_COLOUR.filled()));
    }
    for s in series {
        let style = s.colour.stroke_width(s.width_px);
        c.draw_series(s.lines.iter().map(|l| PathElement::new(l.clone(), style)))
            .map_err(e)?
            .label(s.label.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
    }
    c.configure_series_labels()
        .label_font((FONT, 13))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(e)?;
    root.present().map_err(e)
}

/// Writes an RGB buffer as PNG (OpenCV wants BGR).
fn write_png(path: &Path, w: u32, h: u32, rgb: &[u8]) -> Result<(), Option<opencv::Error>> {
    let bgr: Vec<u8> = rgb
        .chunks_exact(3)
        .flat_map(|p| [p[2], p[1], p[0]])
        .collect();
    let flat = Mat::new_rows_cols_with_data(h as i32, (w * 3) as i32, &bgr)?;
    let img = flat.reshape(3, h as i32)?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|_| None)?;
    }
    match imgcodecs::imwrite(&*path.to_string_lossy(), &img, &Vector::new())? {
        true => Ok(()),
        false => Err(None),
    }
}

/// The range `lo..hi` widened by `pad` of its span on both sides (and never empty).
pub fn padded(lo: f64, hi: f64, pad: f64) -> Range<f64> {
    let span = (hi - lo).abs().max(1e-6);
    (lo - pad * span)..(hi + pad * span)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chart_is_written_as_a_png_with_ink_in_it() {
        let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let path = dir.path().join("c.png");
        let chart = Chart {
            title: "t",
            x_label: "time (s)",
            y_label: "error (m)",
            x_range: 0.0..10.0,
            y_range: 0.0..1.0,
            size_px: (320, 240),
        };
        let series = [Series {
            label: "error".to_string(),
            colour: colour(0),
            width_px: 2,
            lines: vec![vec![(0.0, 0.1), (5.0, 0.9), (10.0, 0.2)]],
        }];
        let bands = [Band {
            label: "kidnap".to_string(),
            x: vec![2.0..3.0],
        }];
        draw(&path, &chart, &bands, &series).unwrap_or_else(|e| panic!("{e}"));
        let img = imgcodecs::imread(&*path.to_string_lossy(), imgcodecs::IMREAD_COLOR)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((img.cols(), img.rows()), (320, 240));
        // The series colour (BGR in OpenCV) is on the image, and so are dark axis and text pixels.
        let data = img.data_bytes().unwrap_or_else(|e| panic!("{e}"));
        let px: Vec<&[u8]> = data.chunks_exact(3).collect();
        let RGBColor(r, g, b) = colour(0);
        assert!(px.iter().any(|p| p == &[b, g, r]), "no series pixels");
        assert!(
            px.iter().filter(|p| p.iter().all(|&c| c < 60)).count() > 200,
            "no axes or text"
        );
    }
}
