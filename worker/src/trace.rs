//! One benchmark episode followed step by step, to see why it went wrong: where the car was,
//! what C commanded and what the expert would have, how well V drew the road in each frame,
//! and what C would have commanded had the same moment been seen in another light.
//!
//! The episode is driven as the evaluation drives it (z = V's mean, the benchmark's seed), so
//! its outcome is the report's. The other light is a counterfactual only: at each step the
//! simulator draws the same moment in the `twin` weather ([`sim::Env::view_in`]), V encodes
//! it, and C is asked for its steer on that z with the same LSTM state, but the car drives on
//! the real frame. The difference between the two steers is what the light alone did to C's
//! answer at that moment; V's score on each frame says whether z still held the road.

use anyhow::{Context, Result, ensure};
use model::score::score_frame;
use model::train_vae::VaeTarget;
use model::{Bundle, Vae};
use serde::Serialize;
use sim::benchmark::BenchmarkEpisode;
use sim::{CameraConfig, Env, EnvConfig, EpisodeSummary, Expert, Frame, NoiseConfig, Weather};
use std::fmt::Write as _;
use std::path::Path;

/// What besides the episode itself a [`trace`] records.
pub struct TraceOptions<'a> {
    /// The weather each moment is also seen in (None: no counterfactual).
    pub twin: Option<Weather>,
    /// The bundle's V with the target it was trained to draw, to score its drawing of each
    /// frame against the simulator's segmentation and picture it (None: neither).
    pub drawing: Option<(&'a Vae, VaeTarget)>,
    /// Keep every n-th step's pictures for [`Trace::write_strip`] (0: none).
    pub picture_every: usize,
}

/// One step: the state the frame was taken in and what was done on it.
#[derive(Clone, Debug, Serialize)]
pub struct TraceStep {
    pub step: u32,
    pub x: f32,
    pub y: f32,
    pub speed_kmh: f32,
    pub route_progress_m: f32,
    /// Signed distance from the route's lane centre, m.
    pub lane_offset_m: f32,
    pub heading_error_rad: f32,
    pub offroad: f32,
    pub otherlane: f32,
    /// C's command on this frame.
    pub steer: f32,
    pub throttle_brake: f32,
    /// The expert's own steer in this state (no noise), for reference.
    pub expert_steer: f32,
    /// V's drawing of this frame scored against the simulator's segmentation (with `drawing`).
    pub road_iou: Option<f64>,
    pub marking_iou: Option<f64>,
    /// Of the pavement's pixels, those V drew as road: a kerb V does not draw is one C cannot
    /// keep its distance from.
    pub pavement_as_road: Option<f64>,
    /// C's steer on the twin view's z with the same LSTM state (with `twin`).
    pub twin_steer: Option<f32>,
    /// The same scores of V's drawing of the twin view, against the same segmentation.
    pub twin_road_iou: Option<f64>,
    pub twin_marking_iou: Option<f64>,
    pub twin_pavement_as_road: Option<f64>,
    /// Root mean square over z's dimensions of z minus the twin view's z.
    pub twin_z_rms: Option<f32>,
}

/// The pictures of one kept step: the camera, V's drawing, the truth in V's colours, and the
/// twin view with V's drawing of it (those that were asked for).
struct StepPictures {
    tiles: Vec<Frame>,
}

pub struct Trace {
    pub episode: BenchmarkEpisode,
    pub twin: Option<Weather>,
    pub summary: EpisodeSummary,
    pub steps: Vec<TraceStep>,
    pictures: Vec<StepPictures>,
}

/// Drives `episode` with controller `params`, recording every step (module docs).
pub fn trace(
    bundle: &Bundle,
    params: &[f32],
    episode: &BenchmarkEpisode,
    opts: &TraceOptions,
) -> Result<Trace> {
    let controller = bundle.controller(params)?;
    let side = bundle.image_size();
    if let Some((vae, _)) = opts.drawing {
        ensure!(
            vae.config == bundle.manifest.vae,
            "the V given to draw is not the bundle's ({:?} against {:?})",
            vae.config,
            bundle.manifest.vae
        );
    }
    let mut env = Env::new(EnvConfig {
        town: episode.condition.town(),
        weather: episode.weather,
        camera: Some(CameraConfig::sized(side, side)),
        segmentation: opts.drawing.is_some(),
        ..EnvConfig::default()
    })?;
    env.reset(episode.spec, episode.seed)
        .with_context(|| format!("starting {episode:?}"))?;
    let mut expert = Expert::new(NoiseConfig::OFF, episode.seed);
    let mut state = model::fast::LstmState::zeros(bundle.manifest.memory.hidden);
    let l = bundle.manifest.memory.latent;
    let (mut steps, mut pictures) = (Vec::new(), Vec::new());
    while !env.done() {
        let m = *env
            .measurements()
            .context("a running episode has measurements")?;
        let twin_view = opts.twin.and_then(|w| env.view_in(w));
        let mut inputs: Vec<&[u8]> = vec![&env.frame().rgb];
        if let Some(t) = &twin_view {
            inputs.push(&t.rgb);
        }
        let z = bundle.encoder.encode_mean(&inputs)?;
        ensure!(
            z.iter().all(|v| v.is_finite()),
            "the encoder gave a non-finite latent at step {}",
            m.step
        );
        let a = controller.act(&z[..l], &state.h)?;
        let twin_steer = match twin_view {
            Some(_) => Some(controller.act(&z[l..2 * l], &state.h)?.steer),
            None => None,
        };
        let twin_z_rms = twin_view.as_ref().map(|_| {
            let sq: f32 = z[..l]
                .iter()
                .zip(&z[l..])
                .map(|(a, b)| (a - b).powi(2))
                .sum();
            (sq / l as f32).sqrt()
        });
        let keep = opts.picture_every > 0 && (m.step as usize).is_multiple_of(opts.picture_every);
        let (mut seen, mut twin_seen) = (Drawing::default(), Drawing::default());
        let mut tiles = vec![env.frame().clone()];
        if let Some((vae, target)) = opts.drawing {
            let seg = env
                .segmentation()
                .context("the segmentation camera is on")?;
            let drawn = vae.decode_rows(&z)?;
            let plane = side * side * 3;
            seen = Drawing::scored(&drawn[..plane], &seg.classes, target)?;
            if twin_view.is_some() {
                twin_seen = Drawing::scored(&drawn[plane..], &seg.classes, target)?;
            }
            if keep {
                tiles.push(picture_of(&drawn[..plane], side));
                tiles.push(truth_picture(&seg.classes, target, side));
                if let Some(t) = &twin_view {
                    tiles.push(t.clone());
                    tiles.push(picture_of(&drawn[plane..], side));
                }
            }
        } else if let (true, Some(t)) = (keep, &twin_view) {
            tiles.push(t.clone());
        }
        if keep {
            pictures.push(StepPictures { tiles });
        }
        let expert_steer = expert.act(&env).clean.steer;
        steps.push(TraceStep {
            step: m.step,
            x: m.pose.position.x,
            y: m.pose.position.y,
            speed_kmh: m.speed_kmh,
            route_progress_m: m.route_progress_m,
            lane_offset_m: m.lane_offset_m,
            heading_error_rad: m.heading_error_rad,
            offroad: m.offroad,
            otherlane: m.otherlane,
            steer: a.steer,
            throttle_brake: a.throttle_brake,
            expert_steer,
            road_iou: seen.road_iou,
            marking_iou: seen.marking_iou,
            pavement_as_road: seen.pavement_as_road,
            twin_steer,
            twin_road_iou: twin_seen.road_iou,
            twin_marking_iou: twin_seen.marking_iou,
            twin_pavement_as_road: twin_seen.pavement_as_road,
            twin_z_rms,
        });
        bundle
            .memory
            .step(&z[..l], [a.steer, a.throttle_brake], &mut state);
        env.step(a.into())
            .with_context(|| format!("step {} of {episode:?}", m.step))?;
    }
    Ok(Trace {
        episode: *episode,
        twin: opts.twin,
        summary: env.summary().context("the episode was reset")?,
        steps,
        pictures,
    })
}

/// How well V drew one frame (all `None`: not scored).
#[derive(Default)]
struct Drawing {
    road_iou: Option<f64>,
    marking_iou: Option<f64>,
    pavement_as_road: Option<f64>,
}

impl Drawing {
    fn scored(drawn: &[f32], classes: &[u8], target: VaeTarget) -> Result<Drawing> {
        let score = score_frame(drawn, classes, target)?;
        let pavement = classes
            .iter()
            .filter(|&&c| c == sim::SegClass::Sidewalk as u8)
            .count();
        // false_road counts shares of all pixels; this is a share of the pavement's.
        let as_road = score.false_road[sim::SegClass::Sidewalk as usize] * classes.len() as f64;
        Ok(Drawing {
            road_iou: Some(score.road_iou),
            marking_iou: score.marking_iou,
            pavement_as_road: (pavement > 0).then(|| as_road / pavement as f64),
        })
    }
}

/// V's output (values in (0, 1)) as a frame.
fn picture_of(drawn: &[f32], side: usize) -> Frame {
    let mut f = Frame::new(side, side);
    for (p, v) in f.rgb.iter_mut().zip(drawn) {
        *p = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    }
    f
}

/// The simulator's segmentation in the colours V was trained to draw.
fn truth_picture(classes: &[u8], target: VaeTarget, side: usize) -> Frame {
    let mut f = Frame::new(side, side);
    for (px, &c) in f.rgb.chunks_exact_mut(3).zip(classes) {
        px.copy_from_slice(&target.class_colour(c));
    }
    f
}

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
            "step,x,y,speed_kmh,route_progress_m,lane_offset_m,heading_error_rad,offroad,otherlane,steer,throttle_brake,expert_steer,road_iou,marking_iou,pavement_as_road,twin_steer,twin_road_iou,twin_marking_iou,twin_pavement_as_road,twin_z_rms\n",
        );
        let o = |v: Option<f64>| v.map_or_else(String::new, |v| format!("{v:.4}"));
        for s in &self.steps {
            let _ = writeln!(
                t,
                "{},{:.3},{:.3},{:.2},{:.2},{:.3},{:.4},{:.3},{:.3},{:.4},{:.4},{:.4},{},{},{},{},{},{},{},{}",
                s.step,
                s.x,
                s.y,
                s.speed_kmh,
                s.route_progress_m,
                s.lane_offset_m,
                s.heading_error_rad,
                s.offroad,
                s.otherlane,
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

/// The benchmark's episodes of `task` under `condition`, in `weather` (None: each of the
/// condition's weathers) at `poses` (empty: all of them).
pub fn select_episodes(
    task: sim::Task,
    condition: sim::Condition,
    weather: Option<Weather>,
    poses: &[usize],
) -> Result<Vec<BenchmarkEpisode>> {
    if let Some(w) = weather {
        ensure!(
            condition.weathers().contains(&w),
            "the {} condition is driven in {}, not in {}",
            condition.name(),
            names(condition.weathers()),
            w.name()
        );
    }
    let all = sim::benchmark::episodes(task, condition);
    let count = sim::benchmark::poses(condition.town(), task).len();
    if let Some(&p) = poses.iter().find(|&&p| p >= count) {
        anyhow::bail!(
            "pose {p} is not one of {}'s: it has poses 0 to {} in {}",
            task.name(),
            count - 1,
            condition.town().name()
        );
    }
    Ok(all
        .into_iter()
        .filter(|e| weather.is_none_or(|w| e.weather == w))
        .filter(|e| poses.is_empty() || poses.contains(&e.pose))
        .collect())
}

fn names(weathers: &[Weather]) -> String {
    let n: Vec<&str> = weathers.iter().map(|w| w.name()).collect();
    n.join(", ")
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
    use sim::{Condition, Task};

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
