//! Camera frames in: JPEG, PNG or raw RGB8 → resized, normalized `[3, S, S]` tensors.

use std::io::Cursor;

use candle_core::{Device, Tensor};
use image::{imageops::FilterType, ImageFormat, ImageReader, RgbImage};

use crate::config::ImageNormalization;
use crate::error::{ModelError, Result};

/// Largest accepted side of an input frame, in pixels.
pub const MAX_FRAME_SIDE: u32 = 4096;
/// Most pixels an input frame may have (2560×1440 fits, 4K does not). Decoding
/// costs by the pixel, however small the file (issue #9's fault probe measured
/// ~230 ms for a 49 kB PNG of 4096×4096), so frames are measured from their
/// header before any decoding.
pub const MAX_FRAME_PIXELS: u64 = 1 << 22;

fn check_pixels(width: u32, height: u32) -> Result<()> {
    let pixels = width as u64 * height as u64;
    if pixels > MAX_FRAME_PIXELS {
        return Err(invalid(format!(
            "{width}x{height} is {pixels} pixels, more than the {MAX_FRAME_PIXELS} accepted; \
             downscale on the robot (the model sees a small square frame)"
        )));
    }
    Ok(())
}

/// One camera frame as it comes off the wire.
#[derive(Debug, Clone, Copy)]
pub enum Frame<'a> {
    /// JPEG or PNG bytes.
    Encoded(&'a [u8]),
    /// Row-major RGB8 pixels, `width * height * 3` bytes.
    Rgb8 {
        data: &'a [u8],
        width: u32,
        height: u32,
    },
}

fn invalid(msg: impl Into<String>) -> ModelError {
    ModelError::InvalidFrame(msg.into())
}

/// A frame's width × height as its header or fields state it, without
/// decoding; `None` where the header cannot be read (decoding then says why).
pub fn frame_pixels_stated(frame: Frame<'_>) -> Option<u64> {
    let (width, height) = match frame {
        Frame::Encoded(bytes) => ImageReader::new(Cursor::new(bytes))
            .with_guessed_format()
            .ok()?
            .into_dimensions()
            .ok()?,
        Frame::Rgb8 { width, height, .. } => (width, height),
    };
    Some(width as u64 * height as u64)
}

/// Decodes a frame into RGB8, checking format, size and byte count.
pub fn decode_frame(frame: Frame<'_>) -> Result<RgbImage> {
    match frame {
        Frame::Encoded(bytes) => {
            if bytes.is_empty() {
                return Err(invalid("image bytes are empty"));
            }
            let open = || {
                ImageReader::new(Cursor::new(bytes))
                    .with_guessed_format()
                    .map_err(|e| invalid(format!("cannot read image: {e}")))
            };
            let mut reader = open()?;
            match reader.format() {
                Some(ImageFormat::Png | ImageFormat::Jpeg) => {}
                Some(other) => {
                    return Err(invalid(format!(
                        "image format {other:?} is not supported; send JPEG, PNG or raw RGB8"
                    )))
                }
                None => {
                    return Err(invalid(
                        "image bytes are neither JPEG nor PNG (unrecognized header)",
                    ))
                }
            }
            let (width, height) = open()?
                .into_dimensions()
                .map_err(|e| invalid(format!("corrupt image header: {e}")))?;
            check_pixels(width, height)?;
            let mut limits = image::Limits::default();
            limits.max_image_width = Some(MAX_FRAME_SIDE);
            limits.max_image_height = Some(MAX_FRAME_SIDE);
            limits.max_alloc = Some(256 << 20);
            reader.limits(limits);
            let img = reader
                .decode()
                .map_err(|e| invalid(format!("corrupt or oversized image: {e}")))?;
            Ok(img.to_rgb8())
        }
        Frame::Rgb8 {
            data,
            width,
            height,
        } => {
            if width == 0 || height == 0 {
                return Err(invalid(format!(
                    "raw RGB8 frame has zero size ({width}x{height})"
                )));
            }
            if width > MAX_FRAME_SIDE || height > MAX_FRAME_SIDE {
                return Err(invalid(format!(
                    "raw RGB8 frame {width}x{height} is larger than {MAX_FRAME_SIDE}x{MAX_FRAME_SIDE}"
                )));
            }
            check_pixels(width, height)?;
            let expected = width as usize * height as usize * 3;
            if data.len() != expected {
                return Err(invalid(format!(
                    "raw RGB8 frame {width}x{height} needs {expected} bytes, got {}",
                    data.len()
                )));
            }
            Ok(RgbImage::from_raw(width, height, data.to_vec()).expect("length checked above"))
        }
    }
}

/// The image filter used to resize frames to the model's size.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Resample {
    Nearest,
    Bilinear,
    Bicubic,
}

impl Resample {
    fn filter(self) -> FilterType {
        match self {
            Resample::Nearest => FilterType::Nearest,
            Resample::Bilinear => FilterType::Triangle,
            Resample::Bicubic => FilterType::CatmullRom,
        }
    }
}

/// Resizes to `size`×`size` (bilinear) and normalizes channel-first: `(p/255 - mean) / std`.
pub fn frame_to_tensor(
    frame: Frame<'_>,
    size: usize,
    norm: &ImageNormalization,
    device: &Device,
) -> Result<Tensor> {
    frame_to_tensor_resampled(frame, size, norm, Resample::Bilinear, device)
}

/// [`frame_to_tensor`] with the resize filter of the checkpoint's choice.
pub fn frame_to_tensor_resampled(
    frame: Frame<'_>,
    size: usize,
    norm: &ImageNormalization,
    resample: Resample,
    device: &Device,
) -> Result<Tensor> {
    let img = decode_frame(frame)?;
    let side = size as u32;
    let img = if img.width() == side && img.height() == side {
        img
    } else {
        image::imageops::resize(&img, side, side, resample.filter())
    };
    let plane = size * size;
    let mut chw = vec![0f32; 3 * plane];
    for (i, px) in img.pixels().enumerate() {
        for c in 0..3 {
            chw[c * plane + i] = (px[c] as f32 / 255.0 - norm.mean[c]) / norm.std[c];
        }
    }
    Ok(Tensor::from_vec(chw, (3, size, size), device)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, 128]));
        let mut out = Cursor::new(Vec::new());
        img.write_to(&mut out, ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn png_jpeg_and_raw_decode_and_resize() {
        let norm = ImageNormalization::default();
        let t = frame_to_tensor(Frame::Encoded(&png(40, 30)), 96, &norm, &Device::Cpu).unwrap();
        assert_eq!(t.dims(), &[3, 96, 96]);
        let img = RgbImage::from_pixel(64, 64, image::Rgb([255, 0, 0]));
        let mut jpg = Cursor::new(Vec::new());
        img.write_to(&mut jpg, ImageFormat::Jpeg).unwrap();
        let t = frame_to_tensor(Frame::Encoded(jpg.get_ref()), 32, &norm, &Device::Cpu).unwrap();
        let red = t
            .get(0)
            .unwrap()
            .mean_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(red > 0.9, "red channel {red}");
        let raw = vec![255u8; 8 * 8 * 3];
        let t = frame_to_tensor(
            Frame::Rgb8 {
                data: &raw,
                width: 8,
                height: 8,
            },
            8,
            &norm,
            &Device::Cpu,
        )
        .unwrap();
        assert_eq!(
            t.flatten_all()
                .unwrap()
                .min(0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
            1.0
        );
    }

    #[test]
    fn a_frame_states_its_pixels_before_decoding() {
        assert_eq!(
            frame_pixels_stated(Frame::Encoded(&png(40, 30))),
            Some(1200)
        );
        let raw = [0u8; 12];
        let frame = Frame::Rgb8 {
            data: &raw,
            width: 2,
            height: 2,
        };
        assert_eq!(frame_pixels_stated(frame), Some(4));
        assert_eq!(frame_pixels_stated(Frame::Encoded(b"\x89PNG\r\n")), None);
        assert_eq!(frame_pixels_stated(Frame::Encoded(&[])), None);
    }

    #[test]
    fn frames_over_the_pixel_limit_are_refused_from_their_header() {
        // A flat PNG is small to send however many pixels it has.
        let big = RgbImage::from_pixel(4096, 4096, image::Rgb([9, 9, 9]));
        let mut bytes = Cursor::new(Vec::new());
        big.write_to(&mut bytes, ImageFormat::Png).unwrap();
        let err = decode_frame(Frame::Encoded(bytes.get_ref()))
            .unwrap_err()
            .to_string();
        assert!(err.contains("4096x4096 is 16777216 pixels"), "{err}");
        let raw = vec![0u8; 2100 * 2100 * 3];
        let err = decode_frame(Frame::Rgb8 {
            data: &raw,
            width: 2100,
            height: 2100,
        })
        .unwrap_err()
        .to_string();
        assert!(err.contains("more than the 4194304 accepted"), "{err}");
        assert!(decode_frame(Frame::Encoded(&png(2560, 1440))).is_ok());
    }

    #[test]
    fn bad_frames_are_errors_that_say_why() {
        let cases: Vec<(Frame, &str)> = vec![
            (Frame::Encoded(&[]), "empty"),
            (
                Frame::Encoded(b"hello world, not an image"),
                "neither JPEG nor PNG",
            ),
            (
                Frame::Rgb8 {
                    data: &[0; 10],
                    width: 2,
                    height: 2,
                },
                "needs 12 bytes, got 10",
            ),
            (
                Frame::Rgb8 {
                    data: &[],
                    width: 0,
                    height: 2,
                },
                "zero size",
            ),
        ];
        for (frame, why) in cases {
            let err = decode_frame(frame).unwrap_err().to_string();
            assert!(err.contains(why), "{err}");
        }
        let mut truncated = png(32, 32);
        truncated.truncate(truncated.len() / 2);
        let err = decode_frame(Frame::Encoded(&truncated))
            .unwrap_err()
            .to_string();
        assert!(err.contains("corrupt"), "{err}");
        let gif = b"GIF89a\x01\x00\x01\x00\x00\x00\x00;";
        let err = decode_frame(Frame::Encoded(gif)).unwrap_err().to_string();
        assert!(
            err.contains("not supported") || err.contains("neither"),
            "{err}"
        );
    }
}
