//! How well V sees the road: the segmentation V draws from z's mean, read back as classes
//! (each pixel the nearest of the target's class colours) and scored against the simulator's
//! segmentation, weather by weather.
//!
//! A controller can only keep to a road that z holds, so this separates "V does not see the
//! road here" from "C does not drive well on what V sees" without running the evolution.

use anyhow::{Result, ensure};
use serde::Serialize;
use sim::SegClass;
use std::collections::BTreeMap;

use crate::dataset::Dataset;
use crate::train_vae::{VaeTarget, check_frames, check_segmentation};
use crate::vae::{Vae, inputs_to_tensor};

/// Scores of the frames of one weather (or of all of them).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct SegScore {
    /// CARLA weather id; `None` for every frame together.
    pub weather: Option<u8>,
    pub frames: usize,
    /// Pixels V drew in their class's colour, of all pixels.
    pub pixel_accuracy: f64,
    /// Intersection over union of the drivable surface (road and lane markings) as V drew it
    /// and as it is.
    pub road_iou: f64,
    /// Of the drivable pixels, those V drew as drivable.
    pub road_recall: f64,
    /// Of all pixels, those V drew as drivable that are not, by their true class (in the order
    /// of [`SegClass::ALL`]): where V draws road that is not there.
    pub false_road: [f64; 8],
    /// Intersection over union of the lane markings as V drew them and as they are: whether z
    /// holds the lines a controller could keep its lane by. `None` for a target that draws
    /// markings as road (`surface`).
    pub marking_iou: Option<f64>,
    /// Of the lane-marking pixels, those V drew as markings (`None` as for `marking_iou`).
    pub marking_recall: Option<f64>,
    /// Intersection over union of the cars and of the pedestrians as V drew them and as they
    /// are: whether z holds the traffic a controller must stop for. `None` where the frames
    /// show none and V drew none.
    pub vehicle_iou: Option<f64>,
    pub pedestrian_iou: Option<f64>,
    /// Of the car and the pedestrian pixels, those V drew as such (`None`: none in the frames).
    pub vehicle_recall: Option<f64>,
    pub pedestrian_recall: Option<f64>,
}

/// Pixel counts behind a [`SegScore`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Counts {
    frames: usize,
    pixels: u64,
    correct: u64,
    road_both: u64,
    road_either: u64,
    road_true: u64,
    false_road: [u64; 8],
    /// Markings drawn as markings, drawn or true, and true; all 0 when the target has no
    /// marking class of its own.
    marking_both: u64,
    marking_either: u64,
    marking_true: u64,
    markings_drawn: bool,
    /// Cars (0) and pedestrians (1) drawn as such and true, drawn or true, and true.
    actor_both: [u64; 2],
    actor_either: [u64; 2],
    actor_true: [u64; 2],
}

impl Counts {
    fn add(&mut self, o: &Counts) {
        self.frames += o.frames;
        self.pixels += o.pixels;
        self.correct += o.correct;
        self.road_both += o.road_both;
        self.road_either += o.road_either;
        self.road_true += o.road_true;
        for (a, b) in self.false_road.iter_mut().zip(o.false_road) {
            *a += b;
        }
        self.marking_both += o.marking_both;
        self.marking_either += o.marking_either;
        self.marking_true += o.marking_true;
        self.markings_drawn |= o.markings_drawn;
        for k in 0..2 {
            self.actor_both[k] += o.actor_both[k];
            self.actor_either[k] += o.actor_either[k];
            self.actor_true[k] += o.actor_true[k];
        }
    }
    fn score(&self, weather: Option<u8>) -> SegScore {
        let ratio = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        SegScore {
            weather,
            frames: self.frames,
            pixel_accuracy: ratio(self.correct, self.pixels),
            road_iou: ratio(self.road_both, self.road_either),
            road_recall: ratio(self.road_both, self.road_true),
            false_road: self.false_road.map(|n| ratio(n, self.pixels)),
            marking_iou: self
                .markings_drawn
                .then(|| ratio(self.marking_both, self.marking_either)),
            marking_recall: self
                .markings_drawn
                .then(|| ratio(self.marking_both, self.marking_true)),
            vehicle_iou: (self.actor_either[0] > 0)
                .then(|| ratio(self.actor_both[0], self.actor_either[0])),
            pedestrian_iou: (self.actor_either[1] > 0)
                .then(|| ratio(self.actor_both[1], self.actor_either[1])),
            vehicle_recall: (self.actor_true[0] > 0)
                .then(|| ratio(self.actor_both[0], self.actor_true[0])),
            pedestrian_recall: (self.actor_true[1] > 0)
                .then(|| ratio(self.actor_both[1], self.actor_true[1])),
        }
    }
}

/// Counts one frame: `drawn` is V's output (`side x side x 3` in [0, 1]), `classes` the
/// simulator's class ids for the same pixels.
fn count_frame(drawn: &[f32], classes: &[u8], target: VaeTarget) -> Counts {
    let palette = palette(target);
    let drivable = |c: [u8; 3]| {
        c == target.class_colour(SegClass::Road as u8)
            || c == target.class_colour(SegClass::LaneMarking as u8)
    };
    let marking = target.class_colour(SegClass::LaneMarking as u8);
    let markings_drawn = marking != target.class_colour(SegClass::Road as u8);
    let mut n = Counts {
        frames: 1,
        markings_drawn,
        ..Counts::default()
    };
    for (px, &class) in drawn.chunks_exact(3).zip(classes) {
        let nearest = palette[nearest_colour(px, &palette)].0;
        let truth = target.class_colour(class);
        n.pixels += 1;
        n.correct += (nearest == truth) as u64;
        let (is, drawn_as) = (drivable(truth), drivable(nearest));
        n.road_true += is as u64;
        n.road_both += (is && drawn_as) as u64;
        n.road_either += (is || drawn_as) as u64;
        if drawn_as && !is {
            n.false_road[(class as usize).min(7)] += 1;
        }
        for (k, actor) in [SegClass::Vehicle, SegClass::Pedestrian]
            .into_iter()
            .enumerate()
        {
            let colour = target.class_colour(actor as u8);
            let (is, drawn_as) = (truth == colour, nearest == colour);
            n.actor_true[k] += is as u64;
            n.actor_both[k] += (is && drawn_as) as u64;
            n.actor_either[k] += (is || drawn_as) as u64;
        }
        if markings_drawn {
            let (is, drawn_as) = (truth == marking, nearest == marking);
            n.marking_true += is as u64;
            n.marking_both += (is && drawn_as) as u64;
            n.marking_either += (is || drawn_as) as u64;
        }
    }
    n
}

/// The colours `target` draws, each with the class drawn in it (for a colour that several
/// classes share, the one whose own colour it is: the road target's background is `Other`).
fn palette(target: VaeTarget) -> Vec<([u8; 3], SegClass)> {
    SegClass::ALL
        .iter()
        .filter(|&&c| target.class_colour(c as u8) == c.palette())
        .map(|&c| (c.palette(), c))
        .collect()
}

/// The index in `palette` of the colour nearest to pixel `px` (3 values in [0, 1]).
fn nearest_colour(px: &[f32], palette: &[([u8; 3], SegClass)]) -> usize {
    let d = |c: &[u8; 3]| {
        (0..3)
            .map(|i| (px[i] * 255.0 - c[i] as f32).powi(2))
            .sum::<f32>()
    };
    (0..palette.len())
        .min_by(|&a, &b| d(&palette[a].0).total_cmp(&d(&palette[b].0)))
        .expect("a palette has colours")
}

/// The classes V drew: each pixel of `drawn` (V's output, 3 values a pixel in [0, 1]) read as
/// the class whose colour is nearest. What a pipeline that needs a segmentation gets from a V
/// trained to draw `target`.
pub fn drawn_classes(drawn: &[f32], target: VaeTarget) -> Result<Vec<u8>> {
    ensure!(
        target != VaeTarget::Frame,
        "a V that draws the frame draws no classes: name the segmentation target it was trained on"
    );
    let palette = palette(target);
    Ok(drawn
        .chunks_exact(3)
        .map(|px| palette[nearest_colour(px, &palette)].1 as u8)
        .collect())
}

/// Scores one frame: `drawn` is V's output for it (`side x side x 3` in [0, 1]), `classes` the
/// simulator's class ids of its pixels.
pub fn score_frame(drawn: &[f32], classes: &[u8], target: VaeTarget) -> Result<SegScore> {
    ensure!(
        target != VaeTarget::Frame,
        "a V that draws the frame draws no classes to score: name the segmentation target it was trained on"
    );
    ensure!(
        drawn.len() == classes.len() * 3,
        "{} drawn values for {} pixels",
        drawn.len(),
        classes.len()
    );
    Ok(count_frame(drawn, classes, target).score(None))
}

/// Scores V on every frame of `data` (which must hold segmentations), per weather and over all,
/// for a V trained to draw `target`.
pub fn score_segmentation(
    vae: &Vae,
    data: &Dataset,
    target: VaeTarget,
    batch: usize,
) -> Result<Vec<SegScore>> {
    ensure!(
        target != VaeTarget::Frame,
        "a V that draws the frame draws no classes to score: name the segmentation target it was trained on"
    );
    check_frames(data, &vae.config)?;
    check_segmentation(data, &vae.config)?;
    let side = vae.config.image_size;
    let (fb, sb) = (vae.config.frame_bytes(), side * side);
    let mut by_weather: BTreeMap<u8, Counts> = BTreeMap::new();
    for s in 0..data.shards() {
        let shard = data.read_shard(s)?;
        let (frames, segs, weathers) = (
            shard.u8("frames")?,
            shard.u8("segmentation")?,
            shard.u8("weather")?,
        );
        let rows = frames.len() / fb;
        for start in (0..rows).step_by(batch.max(1)) {
            let end = (start + batch.max(1)).min(rows);
            let inputs: Vec<&[u8]> = (start..end)
                .map(|r| &frames[r * fb..(r + 1) * fb])
                .collect();
            let (mu, _) = vae.encode(&inputs_to_tensor(&inputs, &vae.config)?)?;
            let drawn: Vec<f32> = vae.decode(&mu)?.flatten_all()?.to_vec1()?;
            for (i, r) in (start..end).enumerate() {
                let n = count_frame(
                    &drawn[i * fb..(i + 1) * fb],
                    &segs[r * sb..(r + 1) * sb],
                    target,
                );
                by_weather.entry(weathers[r]).or_default().add(&n);
            }
        }
    }
    let mut all = Counts::default();
    let mut scores: Vec<SegScore> = by_weather
        .iter()
        .map(|(&w, n)| {
            all.add(n);
            n.score(Some(w))
        })
        .collect();
    scores.push(all.score(None));
    Ok(scores)
}

/// The scores as a Markdown table, one row per weather and one for all frames.
pub fn score_table(scores: &[SegScore]) -> String {
    let mut t = String::from(
        "| weather | frames | pixel accuracy | road IoU | road recall | marking IoU | marking recall | car IoU | car recall | pedestrian IoU | pedestrian recall | drawn as road, not road |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for s in scores {
        let name = s.weather.map_or_else(
            || "all".to_string(),
            |w| {
                sim::Weather::from_id(w)
                    .map_or_else(|_| format!("{w}"), |x| format!("{w} {}", x.name()))
            },
        );
        let false_road: Vec<String> = SegClass::ALL
            .iter()
            .zip(s.false_road)
            .filter(|&(_, share)| share >= 0.001)
            .map(|(c, share)| format!("{:.1} % {c:?}", share * 100.0))
            .collect();
        let or_dash = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.3}"));
        t += &format!(
            "| {name} | {} | {:.3} | {:.3} | {:.3} | {} | {} | {} | {} | {} | {} | {} |\n",
            s.frames,
            s.pixel_accuracy,
            s.road_iou,
            s.road_recall,
            or_dash(s.marking_iou),
            or_dash(s.marking_recall),
            or_dash(s.vehicle_iou),
            or_dash(s.vehicle_recall),
            or_dash(s.pedestrian_iou),
            or_dash(s.pedestrian_recall),
            false_road.join(", ")
        );
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    fn drawn(colours: &[[u8; 3]]) -> Vec<f32> {
        colours
            .iter()
            .flat_map(|c| c.map(|v| v as f32 / 255.0))
            .collect()
    }

    #[test]
    fn drawn_pixels_read_back_as_the_classes_of_their_nearest_colours() {
        let road = SegClass::Road.palette();
        let near_road = [road[0] + 10, road[1] - 10, road[2]];
        let pixels = drawn(&[
            near_road,
            SegClass::Vehicle.palette(),
            SegClass::Other.palette(),
            SegClass::LaneMarking.palette(),
        ]);
        let as_road = drawn_classes(&pixels, VaeTarget::Road).unwrap();
        let want = [
            SegClass::Road,
            SegClass::Vehicle,
            SegClass::Other,
            SegClass::LaneMarking,
        ];
        assert_eq!(as_road, want.map(|c| c as u8));
        // The road target draws the sky in the background's colour: it has none of its own.
        let sky = drawn(&[SegClass::Sky.palette()]);
        assert_eq!(
            drawn_classes(&sky, VaeTarget::Segmentation).unwrap(),
            [SegClass::Sky as u8]
        );
        assert_ne!(
            drawn_classes(&sky, VaeTarget::Road).unwrap(),
            [SegClass::Sky as u8]
        );
        assert!(drawn_classes(&pixels, VaeTarget::Frame).is_err());
    }

    #[test]
    fn pixels_are_read_as_the_nearest_class_colour_and_scored_against_the_truth() {
        let road = SegClass::Road.palette();
        let mark = SegClass::LaneMarking.palette();
        let walk = SegClass::Sidewalk.palette();
        let near_road = [road[0] + 10, road[1] - 10, road[2]];
        // Truth: road, marking, road, sidewalk, building.
        let classes = [0u8, 1, 0, 2, 3];
        // Drawn: a road-ish colour, the marking, sidewalk on the road, sidewalk, road.
        let pixels = drawn(&[near_road, mark, walk, walk, road]);
        let n = count_frame(&pixels, &classes, VaeTarget::Road);
        assert_eq!(n.pixels, 5);
        assert_eq!(n.correct, 3, "road, marking and sidewalk right");
        assert_eq!(n.road_true, 3);
        assert_eq!(n.road_both, 2);
        assert_eq!(
            n.road_either, 4,
            "the building drawn as road joins the union"
        );
        let s = n.score(None);
        assert!((s.road_iou - 0.5).abs() < 1e-12);
        assert!((s.road_recall - 2.0 / 3.0).abs() < 1e-12);
        // The one marking pixel was drawn as one, and nothing else was.
        assert_eq!(s.marking_iou, Some(1.0));
        assert_eq!(s.marking_recall, Some(1.0));
        // A marking drawn as road, and road drawn as a marking: recall 0, IoU 0 of 2.
        let n = count_frame(&drawn(&[road, mark]), &[1, 0], VaeTarget::Road).score(None);
        assert_eq!((n.marking_iou, n.marking_recall), (Some(0.0), Some(0.0)));
        // With the road target the building's truth is the background, whatever V drew.
        let bg = drawn(&[SegClass::Other.palette()]);
        assert_eq!(count_frame(&bg, &[3], VaeTarget::Road).correct, 1);
        assert_eq!(count_frame(&bg, &[3], VaeTarget::Segmentation).correct, 0);
        // Cars and pedestrians: two car pixels, one drawn as a car and one as road; a road
        // pixel drawn as a car; no pedestrian anywhere.
        let car = SegClass::Vehicle.palette();
        let s = count_frame(&drawn(&[car, road, car]), &[4, 4, 0], VaeTarget::Road).score(None);
        assert_eq!(s.vehicle_recall, Some(0.5));
        assert!((s.vehicle_iou.unwrap() - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!((s.pedestrian_iou, s.pedestrian_recall), (None, None));
    }
}
