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

mod report;

pub use report::{BEFORE_DEPARTURE_STEPS, DEPARTURE_M, Stretch, steer_agreement, summary_table};

use anyhow::{Context, Result, ensure};
use model::score::score_frame;
use model::train_vae::VaeTarget;
use model::{Bundle, Vae};
use serde::Serialize;
use sim::benchmark::BenchmarkEpisode;
use sim::{CameraConfig, Env, EnvConfig, EpisodeSummary, Expert, Frame, NoiseConfig, Weather};

/// What besides the episode itself a [`trace`] records.
pub struct TraceOptions<'a> {
    /// The weather each moment is also seen in (None: no counterfactual).
    pub twin: Option<Weather>,
    /// The bundle's V with the target it was trained to draw, to score its drawing of each
    /// frame against the simulator's segmentation and picture it (None: neither).
    pub drawing: Option<(&'a Vae, VaeTarget)>,
    /// Keep every n-th step's pictures for [`Trace::write_strip`] (0: none).
    pub picture_every: usize,
    /// The speed governor between C and the car ([`crate::driving::rollout::DriveOptions::governor_kmh`]).
    pub governor_kmh: Option<f32>,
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
    /// The route planner's command on this frame ([`sim::Command`]).
    pub command: sim::Command,
    /// C's action on this frame.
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
        // The benchmark's rule for collisions, so that the trace is the episode evaluated.
        end_on_collision: crate::driving::rollout::DriveOptions::benchmark().end_on_collision,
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
        let a = controller.act(&z[..l], &state.h, m.command)?;
        let twin_steer = match twin_view {
            Some(_) => Some(controller.act(&z[l..2 * l], &state.h, m.command)?.steer),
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
            command: m.command,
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
        let applied = model::Action {
            throttle_brake: crate::driving::rollout::governed(
                a.throttle_brake,
                m.speed_kmh,
                opts.governor_kmh,
            ),
            ..a
        };
        env.step(applied.into())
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
