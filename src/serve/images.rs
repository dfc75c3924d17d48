//! Compressed images in requests: size checks from the header before any pixel is decoded, and a
//! process-wide budget of decoded bytes, so that a few hundred bytes of PNG or JPEG that declare
//! large dimensions (or 16-bit channels) cannot claim gigabytes, however many calls carry them.

use std::sync::atomic::{AtomicU64, Ordering};

/// Largest side of an image, and of a raw frame.
pub const MAX_IMAGE_SIDE: u32 = 8192;
/// Most bytes one image may decode to (the decoder's own buffer, before conversion to RGB8).
pub const MAX_IMAGE_ALLOC: u64 = 128 << 20;

/// What an image's header says it decodes to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub width: u32,
    pub height: u32,
    /// Peak bytes of decoding it: the decoder's buffer plus the RGB8 copy when it needs one.
    pub decoded_bytes: u64,
}

impl Header {
    pub fn pixels(&self) -> u64 {
        self.width as u64 * self.height as u64
    }
}

/// A reader for a PNG or JPEG with the decoder's limits set; refuses other formats and JPEGs cut short.
fn reader(bytes: &[u8]) -> Result<image::ImageReader<std::io::Cursor<&[u8]>>, String> {
    let mut reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| e.to_string())?;
    if !matches!(
        reader.format(),
        Some(image::ImageFormat::Png | image::ImageFormat::Jpeg)
    ) {
        return Err("not a PNG or JPEG image".into());
    }
    // A JPEG whose end-of-image marker is missing was cut short; the decoder would fill the rest.
    if reader.format() == Some(image::ImageFormat::Jpeg) && !ends_with_eoi(bytes) {
        return Err("truncated JPEG (no end-of-image marker)".into());
    }
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_IMAGE_SIDE);
    limits.max_image_height = Some(MAX_IMAGE_SIDE);
    limits.max_alloc = Some(MAX_IMAGE_ALLOC);
    reader.limits(limits);
    Ok(reader)
}

/// Reads only the header.
pub fn header(bytes: &[u8]) -> Result<Header, String> {
    use image::ImageDecoder;
    let decoder = reader(bytes)?.into_decoder().map_err(|e| e.to_string())?;
    let (width, height) = decoder.dimensions();
    // An RGB8 image is used as decoded; any other layout is converted into an RGB8 copy beside it.
    let copy = match decoder.color_type() {
        image::ColorType::Rgb8 => 0,
        _ => 3 * width as u64 * height as u64,
    };
    let decoded_bytes = decoder.total_bytes() + copy;
    if decoder.total_bytes() > MAX_IMAGE_ALLOC {
        return Err(format!(
            "{width}x{height} {:?} decodes to {} MiB, more than the {} MiB an image may take",
            decoder.color_type(),
            decoder.total_bytes() >> 20,
            MAX_IMAGE_ALLOC >> 20
        ));
    }
    Ok(Header {
        width,
        height,
        decoded_bytes,
    })
}

/// Decodes a PNG or JPEG to RGB8 within the size limits.
pub fn decode(bytes: &[u8]) -> Result<image::RgbImage, String> {
    let decoder = reader(bytes)?.into_decoder().map_err(|e| e.to_string())?;
    Ok(image::DynamicImage::from_decoder(decoder)
        .map_err(|e| e.to_string())?
        .into_rgb8())
}

/// Whether a JPEG ends with its EOI marker `FF D9` (trailing padding allowed).
fn ends_with_eoi(bytes: &[u8]) -> bool {
    let tail = &bytes[bytes.len().saturating_sub(64)..];
    tail.windows(2).any(|w| w == [0xFF, 0xD9])
}

/// Decoded bytes that all calls together may hold at once. A decode that does not fit is refused at
/// once (`RESOURCE_EXHAUSTED`, retryable) rather than queued: a compute thread must not wait.
#[derive(Debug)]
pub struct DecodeBudget {
    capacity: u64,
    used: AtomicU64,
}

/// Bytes held from a [`DecodeBudget`] until dropped.
#[derive(Debug)]
pub struct Reservation<'a> {
    budget: &'a DecodeBudget,
    bytes: u64,
}

impl Drop for Reservation<'_> {
    fn drop(&mut self) {
        self.budget.used.fetch_sub(self.bytes, Ordering::AcqRel);
    }
}

impl DecodeBudget {
    pub fn new(capacity: u64) -> Self {
        Self {
            capacity,
            used: AtomicU64::new(0),
        }
    }

    pub fn capacity(&self) -> u64 {
        self.capacity
    }

    /// Holds `bytes` if they fit beside what other calls hold now.
    pub fn try_reserve(&self, bytes: u64) -> Option<Reservation<'_>> {
        self.used
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |used| {
                used.checked_add(bytes)
                    .filter(|&total| total <= self.capacity)
            })
            .ok()
            .map(|_| Reservation {
                budget: self,
                bytes,
            })
    }

    pub fn in_use(&self) -> u64 {
        self.used.load(Ordering::Acquire)
    }
}

/// The daemon's limits on decoding: per request (declared pixels) and process-wide (bytes held).
#[derive(Debug)]
pub struct DecodeLimits {
    pub budget: DecodeBudget,
    pub max_request_pixels: u64,
}

impl DecodeLimits {
    pub fn new(budget_bytes: u64, max_request_pixels: u64) -> Self {
        Self {
            budget: DecodeBudget::new(budget_bytes),
            max_request_pixels,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truncated_or_foreign_images_are_errors_not_panics() {
        let img = image::DynamicImage::ImageRgb8(image::RgbImage::new(40, 30));
        let png = crate::imageio::png_bytes(&img);
        assert!(decode(&png).is_ok());
        assert!(decode(&png[..png.len() / 2]).is_err());
        assert!(decode(b"GIF89a....").is_err());
    }

    #[test]
    fn the_header_tells_the_decoded_size_before_decoding() {
        let img = image::DynamicImage::ImageRgba16(image::ImageBuffer::new(50, 20));
        let png = crate::imageio::png_bytes(&img);
        let h = header(&png).unwrap();
        assert_eq!((h.width, h.height, h.pixels()), (50, 20, 1000));
        assert_eq!(h.decoded_bytes, 1000 * 8 + 1000 * 3);
        // RGB8 is used as decoded: no copy to count.
        let rgb = image::DynamicImage::ImageRgb8(image::RgbImage::new(50, 20));
        assert_eq!(
            header(&crate::imageio::png_bytes(&rgb))
                .unwrap()
                .decoded_bytes,
            1000 * 3
        );
    }

    #[test]
    fn the_budget_refuses_what_does_not_fit_and_frees_on_drop() {
        let budget = DecodeBudget::new(100);
        let a = budget.try_reserve(60).unwrap();
        assert!(budget.try_reserve(50).is_none());
        let b = budget.try_reserve(40).unwrap();
        assert_eq!(budget.in_use(), 100);
        drop(a);
        assert!(budget.try_reserve(60).is_some(), "freed on drop");
        drop(b);
        assert_eq!(budget.in_use(), 0);
        assert!(budget.try_reserve(u64::MAX).is_none(), "no overflow");
    }
}
