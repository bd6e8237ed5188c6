//! PNG files of the plots, written by the `png` crate (image-rs): 8-bit RGB, no interlace,
//! fast deflate (plots are large flat areas, so the fast level costs little size). Base64 for
//! embedding them in the HTML page.

/// Encodes `rgb` (`width * height * 3` bytes, rows top to bottom; missing bytes are black,
/// extra ones ignored) as a PNG file. Errors: a zero width or height.
///
/// ```
/// let png = lidarmill::report::render::png::encode_rgb(1, 1, &[255, 0, 0]).unwrap_or_default();
/// assert_eq!(&png[1..4], b"PNG");
/// ```
pub fn encode_rgb(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>, png::EncodingError> {
    let len = width as usize * height as usize * 3;
    let mut pixels = std::borrow::Cow::Borrowed(rgb);
    if rgb.len() != len {
        let mut fitted = rgb[..rgb.len().min(len)].to_vec();
        fitted.resize(len, 0);
        pixels = std::borrow::Cow::Owned(fitted);
    }
    let mut out = Vec::with_capacity(len / 8 + 64);
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(png::Compression::Fast);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(&pixels)?;
    writer.finish()?;
    Ok(out)
}

/// Base64 (RFC 4648, with padding), for embedding images in HTML.
pub fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let b = [c[0], *c.get(1).unwrap_or(&0), *c.get(2).unwrap_or(&0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        s.push(A[(n >> 18) as usize & 63] as char);
        s.push(A[(n >> 12) as usize & 63] as char);
        s.push(if c.len() > 1 {
            A[(n >> 6) as usize & 63] as char
        } else {
            '='
        });
        s.push(if c.len() > 2 {
            A[n as usize & 63] as char
        } else {
            '='
        });
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_of_the_rfc_4648_examples() {
        assert_eq!(base64(b""), "");
        assert_eq!(base64(b"f"), "Zg==");
        assert_eq!(base64(b"fo"), "Zm8=");
        assert_eq!(base64(b"foobar"), "Zm9vYmFy");
    }

    #[test]
    fn the_png_decodes_to_its_pixels() {
        let rgb: Vec<u8> = (0..2 * 3 * 3).map(|i| i as u8 * 10).collect();
        let png = encode_rgb(3, 2, &rgb).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
        let decoder = png::Decoder::new(std::io::Cursor::new(&png));
        let mut reader = decoder.read_info().unwrap_or_else(|e| panic!("{e}"));
        let info = reader.info();
        assert_eq!((info.width, info.height), (3, 2));
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(info.bit_depth, png::BitDepth::Eight);
        let mut out = vec![0; reader.output_buffer_size().unwrap_or(0)];
        reader
            .next_frame(&mut out)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(out, rgb);
    }

    #[test]
    fn short_pixel_data_is_padded_black_and_a_zero_size_is_an_error() {
        let png = encode_rgb(2, 1, &[255, 255, 255]).unwrap_or_else(|e| panic!("{e}"));
        let mut reader = png::Decoder::new(std::io::Cursor::new(&png))
            .read_info()
            .unwrap_or_else(|e| panic!("{e}"));
        let mut out = vec![0; 6];
        reader
            .next_frame(&mut out)
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(out, [255, 255, 255, 0, 0, 0]);
        assert!(encode_rgb(0, 5, &[]).is_err());
    }
}
