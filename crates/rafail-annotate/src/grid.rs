//! The grid images shown to the VLM: the [`WINDOW_LEN`] = 4 RGB frames of a window tiled 2 x 2
//! (frame 1 top left, 2 top right, 3 bottom left, 4 bottom right) with a white gutter of
//! [`GUTTER`] pixels between the tiles, encoded as PNG.

use rafail_data::EpisodeStore;

use crate::pairs::{WINDOW_LEN, Window};

/// Width in pixels of the white lines between the tiles of a grid.
pub const GUTTER: usize = 2;

/// Tiles `WINDOW_LEN` frames of `h x w` RGB bytes (concatenated, HWC) 2 x 2; returns the grid's
/// width, height and RGB bytes.
///
/// # Panics
/// If `frames` does not hold exactly `WINDOW_LEN * h * w * 3` bytes.
pub fn tile(frames: &[u8], h: usize, w: usize) -> (usize, usize, Vec<u8>) {
    assert_eq!(
        frames.len(),
        WINDOW_LEN * h * w * 3,
        "frames of {h} x {w} RGB"
    );
    let (width, height) = (2 * w + GUTTER, 2 * h + GUTTER);
    let mut pixels = vec![255u8; width * height * 3];
    for (i, frame) in frames.chunks_exact(h * w * 3).enumerate() {
        let (x0, y0) = ((i % 2) * (w + GUTTER), (i / 2) * (h + GUTTER));
        for (y, row) in frame.chunks_exact(w * 3).enumerate() {
            let at = ((y0 + y) * width + x0) * 3;
            pixels[at..at + w * 3].copy_from_slice(row);
        }
    }
    (width, height, pixels)
}

/// Encodes RGB bytes as an 8-bit PNG.
pub fn encode_png(width: usize, height: usize, rgb: &[u8]) -> Result<Vec<u8>, String> {
    let too_big = |_| format!("a {width} x {height} image is too large for PNG");
    let mut bytes = Vec::new();
    let mut encoder = png::Encoder::new(
        &mut bytes,
        u32::try_from(width).map_err(too_big)?,
        u32::try_from(height).map_err(too_big)?,
    );
    encoder.set_color(png::ColorType::Rgb);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder
        .write_header()
        .map_err(|e| format!("PNG encoding: {e}"))?;
    writer
        .write_image_data(rgb)
        .map_err(|e| format!("PNG encoding: {e}"))?;
    writer.finish().map_err(|e| format!("PNG encoding: {e}"))?;
    Ok(bytes)
}

/// The PNG grid of `window` read from `store`'s `data/img`. Errors when the store has no
/// images or the window is not in the store.
pub fn window_png(store: &EpisodeStore, window: Window) -> Result<Vec<u8>, String> {
    let Some((h, w)) = store.layout().image_hw else {
        return Err(format!(
            "{}: the store has no RGB images (data/img), which the VLM annotator shows; \
             annotate a store with images, or a simulated one with --annotator oracle",
            store.path().display()
        ));
    };
    let episode = window.episode as usize;
    let start = window.start as usize;
    if episode >= store.len() || start + WINDOW_LEN > store.episode_len(episode) {
        return Err(format!(
            "{}: window {window:?} is not within the store",
            store.path().display()
        ));
    }
    let first = store.episode_range(episode).start + start;
    let frames = store
        .images(first..first + WINDOW_LEN)
        .map_err(|e| e.to_string())?
        .ok_or_else(|| format!("{}: data/img is missing", store.path().display()))?;
    let (width, height, grid) = tile(&frames, h, w);
    encode_png(width, height, &grid)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiles_in_reading_order_with_a_gutter() {
        // 4 frames of 1 x 2 pixels, frame i filled with value 10 * (i + 1).
        let frames: Vec<u8> = (0..4u8).flat_map(|i| [10 * (i + 1); 6]).collect();
        let (width, height, grid) = tile(&frames, 1, 2);
        assert_eq!((width, height), (4 + GUTTER, 2 + GUTTER));
        let at = |x: usize, y: usize| grid[(y * width + x) * 3];
        assert_eq!(at(0, 0), 10);
        assert_eq!(at(1, 0), 10);
        assert_eq!(at(2, 0), 255); // gutter
        assert_eq!(at(2 + GUTTER, 0), 20);
        assert_eq!(at(0, 1), 255);
        assert_eq!(at(0, 1 + GUTTER), 30);
        assert_eq!(at(3 + GUTTER, 1 + GUTTER), 40);
    }

    #[test]
    fn png_round_trips() {
        let rgb: Vec<u8> = (0..6 * 4 * 3).map(|i| i as u8).collect();
        let bytes = encode_png(6, 4, &rgb).unwrap();
        let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
        let mut reader = decoder.read_info().unwrap();
        let mut out = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut out).unwrap();
        assert_eq!((info.width, info.height), (6, 4));
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(&out[..info.buffer_size()], &rgb[..]);
    }
}
