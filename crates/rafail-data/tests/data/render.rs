//! `render_frame_png` writes a decodable PNG of the documented size, with entity colours.

use std::fs::File;
use std::io::BufReader;
use std::path::Path;

use crate::common::*;
use rafail_data::{DataError, EpisodeStore, ZarrFormat, entity_colour, frame_png_size};

fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
    let decoder = png::Decoder::new(BufReader::new(File::open(path).expect("open png")));
    let mut reader = decoder.read_info().expect("png header");
    let mut buf = vec![0; reader.output_buffer_size().expect("buffer size")];
    let info = reader.next_frame(&mut buf).expect("png data");
    assert_eq!(info.color_type, png::ColorType::Rgb);
    assert_eq!(info.bit_depth, png::BitDepth::Eight);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

fn has_colour(pixels: &[u8], colour: [u8; 3]) -> bool {
    pixels.chunks_exact(3).any(|p| p == colour)
}

#[test]
fn renders_a_png_of_the_expected_size() {
    let scratch = Scratch::new("render");
    for layout in [full_layout(ZarrFormat::V3), minimal_layout(ZarrFormat::V2)] {
        let path = scratch.path(&format!("store-{}", layout.ground_truth));
        let mut episodes = small_episodes(&layout);
        // Frame 1 of episode 2: known entity labels, including every entity.
        let n = layout.points_per_frame;
        for (i, e) in episodes[2].point_entity[n..2 * n].iter_mut().enumerate() {
            *e = [0, 1, 2, 255][i % 4];
        }
        write_store(&path, &layout, &episodes);
        let store = EpisodeStore::open(&path).expect("open");
        let out = scratch.path(&format!("frame-{}.png", layout.ground_truth));
        rafail_data::render_frame_png(&store, 2, 1, &out).expect("render");

        let (width, height, pixels) = decode(&out);
        assert_eq!((width, height), frame_png_size(store.layout()));
        for entity in [0, 1, 2, 255] {
            assert!(
                has_colour(&pixels, entity_colour(entity)),
                "entity {entity} not drawn"
            );
        }
        if layout.image_hw.is_some() {
            // The image is drawn to the right of the two panels.
            assert!(width > frame_png_size(&minimal_layout(ZarrFormat::V3)).0);
        }
    }
}

#[test]
fn render_reports_bad_indices_and_paths() {
    let scratch = Scratch::new("render-errors");
    let layout = minimal_layout(ZarrFormat::V3);
    let path = scratch.path("store");
    write_store(&path, &layout, &small_episodes(&layout));
    let store = EpisodeStore::open(&path).expect("open");
    let err = rafail_data::render_frame_png(&store, 0, 4, &scratch.path("x.png"))
        .expect_err("step beyond the episode");
    assert!(matches!(err, DataError::OutOfRange { .. }), "{err:?}");
    let err = rafail_data::render_frame_png(&store, 0, 0, &scratch.path("no/such/dir/x.png"))
        .expect_err("unwritable path");
    assert!(matches!(err, DataError::Io { .. }), "{err:?}");
}
