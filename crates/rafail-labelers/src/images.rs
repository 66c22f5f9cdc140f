//! Episode images and their preprocessing: u8 RGB frames are resized (area averaging) to the
//! square network input, scaled to `[0, 1]` and normalised per channel with statistics of the
//! training episodes.

use serde::{Deserialize, Serialize};

/// The RGB frames of one episode, HWC `u8`, frames concatenated (`frames * height * width * 3`
/// bytes), as the store's `data/img` holds them.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct EpisodeImages {
    /// Image height in pixels.
    pub height: usize,
    /// Image width in pixels.
    pub width: usize,
    /// Number of frames.
    pub frames: usize,
    /// `frames * height * width * 3` bytes, row-major HWC per frame.
    pub rgb: Vec<u8>,
}

impl EpisodeImages {
    /// Checks that the byte count matches the shape and the shape is not empty.
    pub fn validate(&self) -> Result<(), String> {
        if self.height == 0 || self.width == 0 {
            return Err(format!(
                "episode images are {}x{}; both sides must be at least 1 pixel",
                self.height, self.width
            ));
        }
        let expected = self.frames * self.height * self.width * 3;
        if self.rgb.len() != expected {
            return Err(format!(
                "episode images hold {} bytes, but {} frames of {}x{} RGB need {expected}",
                self.rgb.len(),
                self.frames,
                self.height,
                self.width
            ));
        }
        Ok(())
    }
}

/// Per-channel mean and standard deviation of `[0, 1]`-scaled pixels (RGB order).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChannelStats {
    /// Channel means.
    pub mean: [f32; 3],
    /// Channel standard deviations (at least `1e-3`, so flat images do not blow up).
    pub std: [f32; 3],
}

impl Default for ChannelStats {
    fn default() -> Self {
        ChannelStats {
            mean: [0.5; 3],
            std: [0.25; 3],
        }
    }
}

/// Sparse area-averaging weights from `src` samples to `dst` samples: for each output sample
/// the covered source samples and their overlap share (summing to 1).
fn area_weights(src: usize, dst: usize) -> Vec<Vec<(usize, f32)>> {
    let scale = src as f64 / dst as f64;
    (0..dst)
        .map(|o| {
            let (lo, hi) = (o as f64 * scale, (o + 1) as f64 * scale);
            let mut taps = Vec::new();
            let mut i = lo.floor() as usize;
            while (i as f64) < hi && i < src {
                let overlap = (hi.min(i as f64 + 1.0) - lo.max(i as f64)).max(0.0);
                if overlap > 0.0 {
                    taps.push((i, (overlap / scale) as f32));
                }
                i += 1;
            }
            taps
        })
        .collect()
}

/// Resizes every frame to `size x size` by area averaging and scales to `[0, 1]`: CHW per
/// frame, frames concatenated (`frames * 3 * size * size` values).
pub fn resize_frames(ep: &EpisodeImages, size: usize) -> Vec<f32> {
    let (h, w) = (ep.height, ep.width);
    let wy = area_weights(h, size);
    let wx = area_weights(w, size);
    let mut out = vec![0.0f32; ep.frames * 3 * size * size];
    let mut rows = vec![0.0f32; 3 * size * w];
    for (t, frame) in ep.rgb.chunks_exact(h * w * 3).enumerate() {
        // Rows first (size x w per channel), then columns.
        rows.fill(0.0);
        for (oy, taps) in wy.iter().enumerate() {
            for &(y, wt) in taps {
                let src = &frame[y * w * 3..(y + 1) * w * 3];
                for x in 0..w {
                    for c in 0..3 {
                        rows[(c * size + oy) * w + x] += wt * f32::from(src[x * 3 + c]);
                    }
                }
            }
        }
        let dst = &mut out[t * 3 * size * size..(t + 1) * 3 * size * size];
        for c in 0..3 {
            for oy in 0..size {
                let row = &rows[(c * size + oy) * w..(c * size + oy + 1) * w];
                for (ox, taps) in wx.iter().enumerate() {
                    let v: f32 = taps.iter().map(|&(x, wt)| wt * row[x]).sum();
                    dst[(c * size + oy) * size + ox] = v / 255.0;
                }
            }
        }
    }
    out
}

/// Channel statistics of resized frames (`frames * 3 * size * size` values each).
pub fn channel_stats<'a>(frames: impl IntoIterator<Item = &'a [f32]>, size: usize) -> ChannelStats {
    let plane = size * size;
    let (mut sum, mut sq, mut n) = ([0.0f64; 3], [0.0f64; 3], 0u64);
    for values in frames {
        for frame in values.chunks_exact(3 * plane) {
            for c in 0..3 {
                for &v in &frame[c * plane..(c + 1) * plane] {
                    sum[c] += f64::from(v);
                    sq[c] += f64::from(v) * f64::from(v);
                }
            }
            n += plane as u64;
        }
    }
    if n == 0 {
        return ChannelStats::default();
    }
    let mut stats = ChannelStats::default();
    for c in 0..3 {
        let mean = sum[c] / n as f64;
        let var = (sq[c] / n as f64 - mean * mean).max(0.0);
        stats.mean[c] = mean as f32;
        stats.std[c] = (var.sqrt() as f32).max(1e-3);
    }
    stats
}

/// Normalises resized frames in place: `(v - mean[c]) / std[c]`.
pub fn normalise(values: &mut [f32], size: usize, stats: &ChannelStats) {
    let plane = size * size;
    for frame in values.chunks_exact_mut(3 * plane) {
        for c in 0..3 {
            let (m, s) = (stats.mean[c], stats.std[c]);
            for v in &mut frame[c * plane..(c + 1) * plane] {
                *v = (*v - m) / s;
            }
        }
    }
}

/// [`resize_frames`] then [`normalise`].
pub fn preprocess(ep: &EpisodeImages, size: usize, stats: &ChannelStats) -> Vec<f32> {
    let mut values = resize_frames(ep, size);
    normalise(&mut values, size, stats);
    values
}

#[cfg(test)]
mod tests {
    use super::*;

    fn episode(
        h: usize,
        w: usize,
        frames: usize,
        f: impl Fn(usize, usize, usize) -> u8,
    ) -> EpisodeImages {
        let mut rgb = Vec::new();
        for t in 0..frames {
            for y in 0..h {
                for x in 0..w {
                    for c in 0..3 {
                        rgb.push(f(t, y * w + x, c));
                    }
                }
            }
        }
        EpisodeImages {
            height: h,
            width: w,
            frames,
            rgb,
        }
    }

    #[test]
    fn area_weights_sum_to_one() {
        for (src, dst) in [(96, 48), (96, 64), (5, 3), (3, 5), (7, 7)] {
            for taps in area_weights(src, dst) {
                let s: f32 = taps.iter().map(|t| t.1).sum();
                assert!((s - 1.0).abs() < 1e-5, "{src}->{dst}: {s}");
            }
        }
    }

    #[test]
    fn resize_halves_by_averaging() {
        // 2x2 image, one frame: pixel values 0, 100, 200, 40 in channel 0.
        let values = [0u8, 100, 200, 40];
        let ep = episode(2, 2, 1, |_, p, c| if c == 0 { values[p] } else { 255 });
        let out = resize_frames(&ep, 1);
        assert_eq!(out.len(), 3);
        assert!((out[0] - 85.0 / 255.0).abs() < 1e-6);
        assert!((out[1] - 1.0).abs() < 1e-6);
        let stats = channel_stats([out.as_slice()], 1);
        assert!((stats.mean[0] - 85.0 / 255.0).abs() < 1e-6);
        assert_eq!(stats.std[0], 1e-3);
    }

    #[test]
    fn normalised_stats_are_standard() {
        let ep = episode(6, 6, 3, |t, p, c| ((t * 31 + p * 7 + c * 50) % 256) as u8);
        let mut v = resize_frames(&ep, 4);
        let stats = channel_stats([v.as_slice()], 4);
        normalise(&mut v, 4, &stats);
        let again = channel_stats([v.as_slice()], 4);
        for c in 0..3 {
            assert!(again.mean[c].abs() < 1e-4);
            assert!((again.std[c] - 1.0).abs() < 1e-3);
        }
    }

    #[test]
    fn validate_names_the_mismatch() {
        let mut ep = episode(2, 2, 2, |_, _, _| 0);
        assert!(ep.validate().is_ok());
        ep.rgb.pop();
        assert!(ep.validate().unwrap_err().contains("need 24"));
    }
}
