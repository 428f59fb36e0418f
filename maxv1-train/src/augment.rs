//! Left-right mirroring of training samples, the one augmentation the trainer offers (off by
//! default: the paper trains on the frames as recorded).
//!
//! A mirrored sample is the world seen in a mirror: the image flipped about its vertical
//! centre line (the RGB-D depth channel with it), every waypoint's `y` negated, and the words
//! `left` and `right` swapped in the description and the instruction, so a scene described as
//! "turn left" shows, and drives, a right turn. The mirror axis is the image's centre column,
//! not the camera's principal point: nuScenes' CAM_FRONT has `cx` 16 px right of centre in
//! 1600 (1 %, 2 px at the tiny preset's 196), so a mirrored frame looks 0.7 deg off straight
//! ahead; the waypoints are mirrored about the ego's x axis exactly.
//! Traffic changes sides in the mirror; the road geometry a planner reads (curvature, lane
//! width, the distance to a stop line) does not.
//!
//! Which draws are mirrored is a pure function of the seed, the epoch and the draw's position
//! in the epoch, so a resumed run mirrors the same samples.

use image::RgbImage;
use maxv1_data::waypoints::HeadingCategory;
use rand::RngExt;

use crate::scheduled_sampling::stream;

/// How a drawn sample is shown to the model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum View {
    /// As recorded.
    #[default]
    Recorded,
    /// Mirrored left-right.
    Mirrored,
}

/// One draw of the sampler: a record of the index and how it is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Draw {
    /// Position in the index.
    pub index: usize,
    /// As recorded or mirrored.
    pub view: View,
}

impl Draw {
    /// Record `index` as recorded.
    pub fn recorded(index: usize) -> Draw {
        Draw { index, view: View::Recorded }
    }
}

/// Salt of the mirroring stream, apart from scheduled sampling's draws at the same position.
const MIRROR_SALT: u64 = 0x6d69_7272_6f72_2121;

/// The view of draw `position` of epoch `epoch`: mirrored with probability `p`.
pub fn view_of(seed: u64, epoch: usize, position: usize, p: f64) -> View {
    if p <= 0.0 {
        return View::Recorded;
    }
    let u: f64 = stream(seed ^ MIRROR_SALT, epoch, position).random();
    if u < p { View::Mirrored } else { View::Recorded }
}

/// The image flipped about its vertical centre line.
pub fn mirror_image(image: &RgbImage) -> RgbImage {
    image::imageops::flip_horizontal(image)
}

/// A row-major `width`-wide map (the depth channel) flipped like the image.
pub fn mirror_rows(map: &mut [f32], width: usize) {
    for row in map.chunks_mut(width.max(1)) {
        row.reverse();
    }
}

/// `text` with the words `left` and `right` swapped (whole words, any case; the first letter's
/// case is kept: `Left` becomes `Right`, `LEFT` becomes `RIGHT`).
pub fn mirror_text(text: &str) -> String {
    let mut out = String::with_capacity(text.len() + 8);
    let mut word = String::new();
    let flush = |word: &mut String, out: &mut String| {
        out.push_str(&swap_side(word));
        word.clear();
    };
    for c in text.chars() {
        if c.is_alphanumeric() {
            word.push(c);
        } else {
            flush(&mut word, &mut out);
            out.push(c);
        }
    }
    flush(&mut word, &mut out);
    out
}

fn swap_side(word: &str) -> String {
    let other = match word.to_lowercase().as_str() {
        "left" => "right",
        "right" => "left",
        _ => return word.to_string(),
    };
    if word.chars().all(|c| c.is_uppercase()) {
        other.to_uppercase()
    } else if word.starts_with(char::is_uppercase) {
        let mut o = other.to_string();
        o[..1].make_ascii_uppercase();
        o
    } else {
        other.to_string()
    }
}

/// The category of the mirrored trajectory.
pub fn mirror_category(c: HeadingCategory) -> HeadingCategory {
    match c {
        HeadingCategory::Left => HeadingCategory::Right,
        HeadingCategory::Right => HeadingCategory::Left,
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn words_left_and_right_swap_whole_and_keep_their_case() {
        assert_eq!(mirror_text("Intersection, turn left, traffic light"), "Intersection, turn right, traffic light");
        assert_eq!(mirror_text("Right turn; LEFT lane, left."), "Left turn; RIGHT lane, right.");
        // Not inside other words.
        assert_eq!(mirror_text("leftover righteous bright"), "leftover righteous bright");
        assert_eq!(mirror_text(""), "");
        assert_eq!(mirror_text(&mirror_text("turn left at the right light")), "turn left at the right light");
    }

    #[test]
    fn the_image_and_a_map_flip_about_the_centre_column() {
        let img = RgbImage::from_fn(3, 2, |x, y| image::Rgb([x as u8, y as u8, 0]));
        let m = mirror_image(&img);
        assert_eq!(m.get_pixel(0, 1).0, [2, 1, 0]);
        assert_eq!(m.get_pixel(2, 0).0, [0, 0, 0]);
        let mut map = vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        mirror_rows(&mut map, 3);
        assert_eq!(map, vec![3.0, 2.0, 1.0, 6.0, 5.0, 4.0]);
    }

    #[test]
    fn the_mirrored_share_follows_p_and_the_draws_repeat() {
        let n = 4000;
        let mirrored = |p| (0..n).filter(|&i| view_of(7, 1, i, p) == View::Mirrored).count();
        assert_eq!(mirrored(0.0), 0);
        assert_eq!(mirrored(1.0), n);
        let half = mirrored(0.5);
        assert!((1850..2150).contains(&half), "{half} of {n}");
        // Resumed runs draw the same; another epoch draws afresh.
        let a: Vec<View> = (0..64).map(|i| view_of(7, 1, i, 0.5)).collect();
        assert_eq!(a, (0..64).map(|i| view_of(7, 1, i, 0.5)).collect::<Vec<_>>());
        assert_ne!(a, (0..64).map(|i| view_of(7, 2, i, 0.5)).collect::<Vec<_>>());
        assert_eq!(mirror_category(HeadingCategory::Left), HeadingCategory::Right);
        assert_eq!(mirror_category(HeadingCategory::Wait), HeadingCategory::Wait);
    }
}
