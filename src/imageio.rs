//! PNG encoding and decoding shared by the CLI, the evaluator and the daemon.

use std::io::Cursor;
use std::path::Path;

/// PNG bytes of `img`.
pub fn png_bytes(img: &image::DynamicImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
        .expect("PNG encoding into memory does not fail");
    out
}

/// Writes `img` as a PNG through [`crate::fsio::atomic_write`].
pub fn save_png_atomic(img: &image::DynamicImage, path: &Path) -> std::io::Result<()> {
    crate::fsio::atomic_write(path, &png_bytes(img))
}

/// A grayscale image of `height × width` from values in [0, 1].
pub fn gray_from_unit(values: &[f32], height: usize, width: usize) -> image::GrayImage {
    let bytes = values
        .iter()
        .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    image::GrayImage::from_raw(width as u32, height as u32, bytes).expect("size matches")
}
