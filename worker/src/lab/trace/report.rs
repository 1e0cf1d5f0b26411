//! What a traced episode is written as: every step as CSV, the episode in stretches, its
//! picture strip, and over many episodes the summary of where and why they left the lane.

use super::{Trace, TraceStep};
use anyhow::{Context, Result};
use serde::Serialize;
use sim::Frame;
use std::fmt::Write as _;
use std::path::Path;

/// Means over a stretch of steps, for the summary table.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct Stretch {
    pub from_step: u32,
    pub to_step: u32,
    pub mean_abs_lane_offset_m: f32,
    pub mean_steer: f32,
    pub mean_expert_steer: f32,
    pub mean_twin_steer: Option<f32>,
    /// Mean of |steer - twin steer|: how much the light alone moved C's answer.
    pub mean_abs_twin_steer_change: Option<f32>,
    pub mean_road_iou: Option<f64>,
    pub mean_twin_road_iou: Option<f64>,
    /// Over the steps whose frame shows pavement.
    pub mean_pavement_as_road: Option<f64>,
    pub mean_twin_pavement_as_road: Option<f64>,
}

impl Stretch {
    pub fn of(steps: &[TraceStep]) -> Stretch {
        let n = steps.len().max(1) as f32;
        let mean = |f: &dyn Fn(&TraceStep) -> f32| steps.iter().map(f).sum::<f32>() / n;
        let mean_opt = |f: &dyn Fn(&TraceStep) -> Option<f64>| -> Option<f64> {
            let v: Option<Vec<f64>> = steps.iter().map(f).collect();
            v.filter(|v| !v.is_empty())
                .map(|v| v.iter().sum::<f64>() / v.len() as f64)
        };
        // Not every frame shows pavement: the mean of those that do.
        let mean_some = |f: &dyn Fn(&TraceStep) -> Option<f64>| -> Option<f64> {
            let v: Vec<f64> = steps.iter().filter_map(f).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let twin = |f: &dyn Fn(&TraceStep, f32) -> f32| -> Option<f32> {
            let v: Option<Vec<f32>> = steps
                .iter()
                .map(|s| s.twin_steer.map(|t| f(s, t)))
                .collect();
            v.filter(|v| !v.is_empty())
                .map(|v| v.iter().sum::<f32>() / v.len() as f32)
        };
        Stretch {
            from_step: steps.first().map_or(0, |s| s.step),
            to_step: steps.last().map_or(0, |s| s.step),
            mean_abs_lane_offset_m: mean(&|s| s.lane_offset_m.abs()),
            mean_steer: mean(&|s| s.steer),
            mean_expert_steer: mean(&|s| s.expert_steer),
            mean_twin_steer: twin(&|_, t| t),
            mean_abs_twin_steer_change: twin(&|s, t| (s.steer - t).abs()),
            mean_road_iou: mean_opt(&|s| s.road_iou),
            mean_twin_road_iou: mean_opt(&|s| s.twin_road_iou),
            mean_pavement_as_road: mean_some(&|s| s.pavement_as_road),
            mean_twin_pavement_as_road: mean_some(&|s| s.twin_pavement_as_road),
        }
    }
}

impl Trace {
    /// The episode in stretches of `len` steps (the last may be shorter).
    pub fn stretches(&self, len: usize) -> Vec<Stretch> {
        self.steps.chunks(len.max(1)).map(Stretch::of).collect()
    }

    /// The stretches as a Markdown table.
    pub fn table(&self, len: usize) -> String {
        let twin = self
            .twin
            .map_or_else(|| "twin".to_string(), |w| w.name().to_string());
        let mut t = format!(
            "| steps | mean abs lane offset, m | C's steer | expert's steer | C's steer in {twin} | abs change | V's road IoU | in {twin} | pavement V drew as road | in {twin} |\n|---|---|---|---|---|---|---|---|---|---|\n"
        );
        let f32s = |v: Option<f32>| v.map_or_else(|| "-".to_string(), |v| format!("{v:+.3}"));
        let f64s = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.3}"));
        for s in self.stretches(len) {
            let _ = writeln!(
                t,
                "| {}-{} | {:.2} | {:+.3} | {:+.3} | {} | {} | {} | {} | {} | {} |",
                s.from_step,
                s.to_step,
                s.mean_abs_lane_offset_m,
                s.mean_steer,
                s.mean_expert_steer,
                f32s(s.mean_twin_steer),
                s.mean_abs_twin_steer_change
                    .map_or_else(|| "-".to_string(), |v| format!("{v:.3}")),
                f64s(s.mean_road_iou),
                f64s(s.mean_twin_road_iou),
                f64s(s.mean_pavement_as_road),
                f64s(s.mean_twin_pavement_as_road),
            );
        }
        t
    }

    /// Every step as CSV, one row per step.
    pub fn csv(&self) -> String {
        let mut t = String::from(
            "step,x,y,speed_kmh,route_progress_m,lane_offset_m,heading_error_rad,offroad,otherlane,command,steer,throttle_brake,expert_steer,road_iou,marking_iou,pavement_as_road,twin_steer,twin_road_iou,twin_marking_iou,twin_pavement_as_road,twin_z_rms\n",
        );
        let o = |v: Option<f64>| v.map_or_else(String::new, |v| format!("{v:.4}"));
        for s in &self.steps {
            let _ = writeln!(
                t,
                "{},{:.3},{:.3},{:.2},{:.2},{:.3},{:.4},{:.3},{:.3},{},{:.4},{:.4},{:.4},{},{},{},{},{},{},{},{}",
                s.step,
                s.x,
                s.y,
                s.speed_kmh,
                s.route_progress_m,
                s.lane_offset_m,
                s.heading_error_rad,
                s.offroad,
                s.otherlane,
                s.command,
                s.steer,
                s.throttle_brake,
                s.expert_steer,
                o(s.road_iou),
                o(s.marking_iou),
                o(s.pavement_as_road),
                o(s.twin_steer.map(f64::from)),
                o(s.twin_road_iou),
                o(s.twin_marking_iou),
                o(s.twin_pavement_as_road),
                o(s.twin_z_rms.map(f64::from)),
            );
        }
        t
    }

    /// One PNG with a column per kept step (every `picture_every`-th) and a row per kind of
    /// picture: the camera, V's drawing, the truth, then the twin view and V's drawing of it.
    pub fn write_strip(&self, path: &Path) -> Result<()> {
        let Some(first) = self.pictures.first() else {
            anyhow::bail!("no pictures were kept (picture_every was 0)");
        };
        let (side, rows, gap) = (first.tiles[0].width, first.tiles.len(), 2);
        let (w, h) = (
            self.pictures.len() * (side + gap) + gap,
            rows * (side + gap) + gap,
        );
        let mut strip = Frame::new(w, h);
        strip.rgb.fill(255);
        for (c, p) in self.pictures.iter().enumerate() {
            for (r, tile) in p.tiles.iter().enumerate() {
                let (x0, y0) = (gap + c * (side + gap), gap + r * (side + gap));
                for y in 0..side {
                    let src = &tile.rgb[y * side * 3..(y + 1) * side * 3];
                    let at = ((y0 + y) * w + x0) * 3;
                    strip.rgb[at..at + side * 3].copy_from_slice(src);
                }
            }
        }
        sim::picture::save_png(&strip, path)
    }
}

impl Trace {
    /// Where this episode's files go under a trace directory.
    pub fn dir_name(&self) -> String {
        format!(
            "{}_{}_pose{:02}",
            self.episode.condition.name(),
            self.episode.weather.name(),
            self.episode.pose
        )
    }

    /// `trace.csv` (every step), `stretches.md` (the table in stretches of `stretch` steps) and,
    /// when pictures were kept, `strip.png`.
    pub fn write(&self, dir: &Path, stretch: usize) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let put = |name: &str, text: String| {
            let p = dir.join(name);
            std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))
        };
        put("trace.csv", self.csv())?;
        put("stretches.md", self.table(stretch))?;
        if !self.pictures.is_empty() {
            self.write_strip(&dir.join("strip.png"))?;
        }
        Ok(())
    }
}

/// How far from its lane's centre the car's centre is when it is said to have left its lane,
/// m: within 0.1 m of the edge of Town02's 3.2 m lanes.
pub const DEPARTURE_M: f32 = 1.5;
/// The stretch before a departure that [`summary_table`] looks at: 2 s.
pub const BEFORE_DEPARTURE_STEPS: usize = 20;

impl Trace {
    /// The first step the car's centre was more than [`DEPARTURE_M`] from its lane's centre.
    pub fn departure(&self) -> Option<usize> {
        self.steps
            .iter()
            .position(|s| s.lane_offset_m.abs() > DEPARTURE_M)
    }

    /// The [`BEFORE_DEPARTURE_STEPS`] steps before the departure, or the whole episode when
    /// the car kept its lane.
    pub fn approach(&self) -> &[TraceStep] {
        match self.departure() {
            Some(d) => &self.steps[d.saturating_sub(BEFORE_DEPARTURE_STEPS)..d.max(1)],
            None => &self.steps,
        }
    }
}

/// The correlation of C's steer with the expert's, and of C's steer on the twin view with the
/// expert's, over every step of `traces` with the car's centre within [`DEPARTURE_M`] of its
/// lane's centre: how much of the road's bends C follows at all (`None`: no such steps, or
/// no twin).
pub fn steer_agreement(traces: &[Trace]) -> (Option<f64>, Option<f64>) {
    let steps: Vec<&TraceStep> = traces
        .iter()
        .flat_map(|t| &t.steps)
        .filter(|s| s.lane_offset_m.abs() <= DEPARTURE_M)
        .collect();
    let expert: Vec<f64> = steps.iter().map(|s| f64::from(s.expert_steer)).collect();
    let own: Vec<f64> = steps.iter().map(|s| f64::from(s.steer)).collect();
    let twin: Option<Vec<f64>> = steps.iter().map(|s| s.twin_steer.map(f64::from)).collect();
    (
        correlation(&expert, &own),
        twin.and_then(|t| correlation(&expert, &t)),
    )
}

/// Pearson's correlation (`None` for fewer than two points or a constant series).
fn correlation(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len() as f64;
    if x.len() < 2 || x.len() != y.len() {
        return None;
    }
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx).powi(2);
        syy += (b - my).powi(2);
    }
    (sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
}

/// One row per traced episode: how it ended, when the car left its lane, and over the 2 s
/// before that (the whole episode if it never did) how much the light alone moved C's steer,
/// how far C's steer was from the expert's, and how well V drew the road in each light; then
/// the means of those over the failed episodes' approaches and over the successful episodes.
pub fn summary_table(traces: &[Trace]) -> String {
    let twin = traces
        .iter()
        .find_map(|t| t.twin)
        .map_or_else(|| "twin".to_string(), |w| w.name().to_string());
    let mut t = format!(
        "| episode | ended | steps | left its lane at step | over | mean abs change of C's steer in {twin} | mean C's steer minus the expert's | V's road IoU | in {twin} | pavement V drew as road | in {twin} |\n|---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    let o3 = |v: Option<f32>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.3}"));
    let o64 = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.3}"));
    for tr in traces {
        let approach = tr.approach();
        let s = Stretch::of(approach);
        let _ = writeln!(
            t,
            "| {} | {} | {} | {} | steps {}-{} | {} | {:+.3} | {} | {} | {} | {} |",
            tr.dir_name(),
            if tr.summary.success {
                "success"
            } else {
                crate::evaluate::ending(tr.summary.outcome)
            },
            tr.summary.steps,
            tr.departure()
                .map_or_else(|| "-".to_string(), |d| tr.steps[d].step.to_string()),
            s.from_step,
            s.to_step,
            o3(s.mean_abs_twin_steer_change),
            s.mean_steer - s.mean_expert_steer,
            o64(s.mean_road_iou),
            o64(s.mean_twin_road_iou),
            o64(s.mean_pavement_as_road),
            o64(s.mean_twin_pavement_as_road),
        );
    }
    let (own, seen_twin) = steer_agreement(traces);
    let r = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.3}"));
    let _ = writeln!(
        t,
        "\nCorrelation of C's steer with the expert's over every step in the lane: {} (in {twin}: {})\n",
        r(own),
        r(seen_twin)
    );
    for (label, success) in [("failed", false), ("successful", true)] {
        let of: Vec<Stretch> = traces
            .iter()
            .filter(|tr| tr.summary.success == success)
            .map(|tr| Stretch::of(tr.approach()))
            .collect();
        if of.is_empty() {
            continue;
        }
        let n = of.len() as f64;
        let mean = |f: &dyn Fn(&Stretch) -> Option<f64>| -> Option<f64> {
            let v: Option<Vec<f64>> = of.iter().map(f).collect();
            v.map(|v| v.iter().sum::<f64>() / n)
        };
        let mean_some = |f: &dyn Fn(&Stretch) -> Option<f64>| -> Option<f64> {
            let v: Vec<f64> = of.iter().filter_map(f).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let _ = writeln!(
            t,
            "| mean of the {} {label} | | | | | {} | {:+.3} | {} | {} | {} | {} |",
            of.len(),
            o64(mean(&|s| s.mean_abs_twin_steer_change.map(f64::from))),
            mean(&|s| Some(f64::from(s.mean_steer - s.mean_expert_steer))).unwrap_or(0.0),
            o64(mean(&|s| s.mean_road_iou)),
            o64(mean(&|s| s.mean_twin_road_iou)),
            o64(mean_some(&|s| s.mean_pavement_as_road)),
            o64(mean_some(&|s| s.mean_twin_pavement_as_road)),
        );
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::lab::trace::select_episodes;
    use sim::{Condition, Env, EnvConfig, Task, Weather};

    fn step(step: u32, lane_offset_m: f32, steer: f32, twin_steer: f32) -> TraceStep {
        TraceStep {
            step,
            x: 0.0,
            y: 0.0,
            speed_kmh: 20.0,
            route_progress_m: step as f32,
            lane_offset_m,
            heading_error_rad: 0.0,
            offroad: 0.0,
            otherlane: 0.0,
            command: sim::Command::LaneFollow,
            steer,
            throttle_brake: 0.5,
            expert_steer: 0.0,
            road_iou: Some(0.9),
            marking_iou: Some(0.5),
            pavement_as_road: step.is_multiple_of(2).then_some(0.25),
            twin_steer: Some(twin_steer),
            twin_road_iou: Some(0.8),
            twin_marking_iou: Some(0.6),
            twin_pavement_as_road: None,
            twin_z_rms: Some(0.1),
        }
    }

    fn trace_of(steps: Vec<TraceStep>) -> Trace {
        let episode = select_episodes(Task::Straight, Condition::NewTown, None, &[4]).unwrap()[0];
        let mut env = Env::new(EnvConfig {
            town: episode.condition.town(),
            camera: None,
            ..EnvConfig::default()
        })
        .unwrap();
        env.reset(episode.spec, episode.seed).unwrap();
        Trace {
            episode,
            twin: Some(Weather::CLEAR_NOON),
            summary: env.summary().unwrap(),
            steps,
            pictures: Vec::new(),
        }
    }

    #[test]
    fn the_steer_agreement_counts_only_the_steps_in_the_lane() {
        // C steers as the expert does while in the lane and against it once off the road;
        // seen in the twin light it steers at random-looking constants.
        let steps: Vec<TraceStep> = (0..40)
            .map(|i| {
                let expert = ((i % 7) as f32 - 3.0) * 0.1;
                let off = i >= 30;
                let mut s = step(i, if off { 3.0 } else { 0.2 }, 0.0, 0.0);
                s.expert_steer = expert;
                s.steer = if off { -expert } else { 2.0 * expert + 0.1 };
                s.twin_steer = Some(if i % 2 == 0 { 0.3 } else { -0.3 });
                s
            })
            .collect();
        let (own, twin) = steer_agreement(&[trace_of(steps)]);
        assert!((own.unwrap() - 1.0).abs() < 1e-9, "{own:?}");
        assert!(twin.unwrap().abs() < 0.5, "{twin:?}");
        assert_eq!(correlation(&[1.0, 1.0, 1.0], &[0.0, 1.0, 2.0]), None);
        assert_eq!(correlation(&[1.0], &[2.0]), None);
    }

    #[test]
    fn the_approach_is_the_two_seconds_before_the_car_leaves_its_lane() {
        // Drifting 0.05 m a step: past 1.5 m at step 31; the light moves the steer by 0.1
        // from step 20 on and by nothing before.
        let steps: Vec<TraceStep> = (0..50)
            .map(|i| {
                let twin = if i >= 20 { 0.1 } else { 0.0 };
                step(i, -0.05 * i as f32, 0.2, 0.2 + twin)
            })
            .collect();
        let t = trace_of(steps);
        assert_eq!(t.departure(), Some(31));
        let approach = t.approach();
        assert_eq!((approach[0].step, approach.len()), (11, 20));
        let s = Stretch::of(approach);
        assert!((s.mean_abs_twin_steer_change.unwrap() - 0.055).abs() < 1e-6);
        assert!((s.mean_road_iou.unwrap() - 0.9).abs() < 1e-12);
        assert!(s.mean_twin_pavement_as_road.is_none());
        assert!((s.mean_pavement_as_road.unwrap() - 0.25).abs() < 1e-12);
        let table = summary_table(std::slice::from_ref(&t));
        assert!(
            table.contains("| 31 | steps 11-30 | 0.055 | +0.200 | 0.900 | 0.800 | 0.250 | - |"),
            "{table}"
        );
        // The episode never started, so it counts as a failure in the means.
        assert!(
            table.contains(
                "| mean of the 1 failed | | | | | 0.055 | +0.200 | 0.900 | 0.800 | 0.250 | - |"
            ),
            "{table}"
        );
        assert!(!table.contains("successful"), "{table}");
        // A car that keeps its lane is looked at whole.
        let kept = trace_of((0..30).map(|i| step(i, 0.3, 0.0, 0.0)).collect());
        assert_eq!(kept.departure(), None);
        assert_eq!(kept.approach().len(), 30);
        // Stretches cover every step once.
        let rows = kept.stretches(8);
        assert_eq!(
            rows.iter()
                .map(|s| (s.from_step, s.to_step))
                .collect::<Vec<_>>(),
            [(0, 7), (8, 15), (16, 23), (24, 29)]
        );
    }
}
