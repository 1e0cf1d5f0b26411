//! Episodes: a gym-like environment (`reset`, `step`) with CoRL2017's rules.
//!
//! An episode drives from a start spawn point to a goal spawn point along the planned route. It
//! succeeds when the car comes within 2.0 m (straight line) of the goal; it times out after the
//! route's length at 10 km/h plus 10 s of simulated time; and, by default, it ends on the first
//! collision, as in the paper (`end_on_collision`). The observation is the camera frame, read
//! with [`Env::frame`] after each call so that no frame is copied.

use crate::camera::{CameraConfig, Frame, SegFrame};
use crate::error::SimError;
use crate::geom::{Vec2, segment_distance};
use crate::infraction::{OFFROAD_THRESHOLD, OTHERLANE_THRESHOLD, count_infractions};
use crate::measure::{Collision, CollisionKind, Measurements, footprint_fractions};
use crate::render::{ActorBox, Renderer};
use crate::reward::RewardConfig;
use crate::town::{Polyline, Route, Town, TownId};
use crate::traffic::{Traffic, TrafficConfig};
use crate::vehicle::{Action, DT, Vehicle, VehicleParams};
use crate::weather::{Look, Weather};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Contacts this many steps apart or fewer are one collision: a car held against a wall by
/// its throttle bumps it again and again (1 s at 10 Hz).
pub const COLLISION_MERGE_STEPS: u32 = 10;

/// Success radius around the goal, metres.
pub const SUCCESS_RADIUS_M: f32 = 2.0;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvConfig {
    pub town: TownId,
    pub weather: Weather,
    /// The front camera; `None` skips rendering (the expert and tests of the rules need no frames).
    pub camera: Option<CameraConfig>,
    /// Also render the semantic-segmentation camera.
    pub segmentation: bool,
    pub reward: RewardConfig,
    /// End the episode on the first collision (the paper does; CARLA's benchmark does not).
    /// Off, whatever the car hits stops it: it stays where it was before the step that hit,
    /// at a standstill, as a car against a wall does.
    pub end_on_collision: bool,
    pub vehicle: VehicleParams,
    /// Steering disturbance: each episode the car pulls to one side by a constant drawn from its
    /// seed in [-pull, pull] (a wheel-alignment error) and the steering has a little play (a
    /// mean-reverting random walk of this size). A real car never drives straight on its own,
    /// and a controller must look at the road to stay in its lane; 0 turns either off.
    pub steering_pull: f32,
    pub steering_play: f32,
    /// Camera mount jitter: each episode the camera sits at its configured height times a
    /// factor drawn from the episode's seed in [1 - J, 1 + J] (0: always the configured
    /// height). Seen from a camera k times higher, the ground looks as it would with every
    /// width on it divided by k, so this shows narrower and wider lanes and pavements than the
    /// town has. Real fleets mount cameras at different heights, too.
    #[serde(default)]
    pub camera_height_jitter: f32,
    /// Material jitter: each episode every surface (asphalt, pavement, kerb, verge, markings,
    /// walls) is drawn with its red, green and blue scaled by gains drawn from the episode's
    /// seed in [1 - J, 1 + J], each surface its own (0: the town's own colours). Unlike a tint
    /// of the whole frame, this changes the contrast between materials, so a V trained on it
    /// cannot tell road from pavement by their colours alone. The segmentation is unchanged.
    #[serde(default)]
    pub material_jitter: f32,
    /// Pavement in the asphalt's colour: each episode draws the pavement's colour a share `u`
    /// of the way towards the asphalt's, `u` drawn from the episode's seed in [0, B] (before
    /// the material jitter's gains; the kerb stone is left as it is). Town01's grey pavement
    /// stands far brighter than its dark asphalt, Town02's red paving barely brighter than its
    /// light asphalt, and in a low sun barely at all: a V that only saw the first finds the
    /// kerb by its brightness and loses it in the second. 0: off.
    pub pavement_blend: f32,
    /// Which restyled copy of the town to drive in ([`crate::town::TownStyle::restyled`]: its
    /// widths, buildings and markings redrawn; 0: the town itself). Spawn points, and so
    /// episode specs, are the copy's own.
    #[serde(default)]
    pub town_variant: u32,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            town: TownId::Town01,
            weather: Weather::CLEAR_NOON,
            camera: Some(CameraConfig::default()),
            segmentation: false,
            reward: RewardConfig::default(),
            end_on_collision: true,
            vehicle: VehicleParams::default(),
            steering_pull: 0.03,
            steering_play: 0.02,
            camera_height_jitter: 0.0,
            material_jitter: 0.0,
            pavement_blend: 0.0,
            town_variant: 0,
        }
    }
}

/// Where an episode starts and ends, and who else is on the road.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    pub start: usize,
    pub goal: usize,
    pub traffic: TrafficConfig,
}

/// Why an episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Outcome {
    Success,
    Collision(CollisionKind),
    TimeOut,
}

/// What one step returns; the observation is [`Env::frame`].
#[derive(Clone, Copy, Debug)]
pub struct StepResult {
    pub reward: f32,
    /// The episode ended by its rules (goal reached, collision).
    pub terminated: bool,
    /// The episode ran out of time.
    pub truncated: bool,
    pub outcome: Option<Outcome>,
    pub measurements: Measurements,
}

/// An ended (or running) episode in the terms of CARLA's benchmark.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    pub spec: EpisodeSpec,
    pub outcome: Option<Outcome>,
    pub success: bool,
    pub steps: u32,
    pub time_s: f32,
    pub return_: f32,
    pub route_km: f32,
    pub final_distance_km: f32,
    pub km_driven: f32,
    pub offroad_infractions: usize,
    pub otherlane_infractions: usize,
    pub collisions_vehicles: usize,
    pub collisions_pedestrians: usize,
    pub collisions_other: usize,
    /// Lane keeping: the mean and the largest distance of the car's centre from the route's
    /// centreline over the episode's steps, metres.
    #[serde(default)]
    pub mean_lane_offset_m: f32,
    #[serde(default)]
    pub max_lane_offset_m: f32,
    /// How near the car's centre came to the goal, metres, along the path it drove (between
    /// steps too): below [`SUCCESS_RADIUS_M`] when it succeeded; just above it for a car that
    /// passed the goal a little off the lane, far above it for one that never got there.
    #[serde(default)]
    pub closest_to_goal_m: f32,
    /// The step during which the car came nearest the goal (0: it never moved), and its
    /// distance from the route's centreline after that step, metres: whether a near miss is
    /// a car that drifted off its lane at the goal, and how far into the episode that was.
    #[serde(default)]
    pub closest_to_goal_step: u32,
    #[serde(default)]
    pub lane_offset_at_closest_m: f32,
}

impl EpisodeSummary {
    /// Collisions of every kind.
    pub fn collisions(&self) -> usize {
        self.collisions_other + self.collisions_vehicles + self.collisions_pedestrians
    }

    /// Success under the paper's rule, where the first collision ends the episode: the goal
    /// reached with no collision on the way. An episode driven with
    /// [`EnvConfig::end_on_collision`] off (CoRL2017's rule) therefore tells both: the steps
    /// before its first collision are those the paper's rule would have driven.
    pub fn collision_free_success(&self) -> bool {
        self.success && self.collisions() == 0
    }

    /// Fraction of the route's distance covered (1 when the goal was reached), as CARLA's
    /// benchmark averages it.
    pub fn completion(&self) -> f32 {
        if self.success {
            1.0
        } else {
            (1.0 - self.final_distance_km / self.route_km.max(1e-6)).clamp(0.0, 1.0)
        }
    }
}

/// The planner's distance to the goal (see [`Measurements::distance_to_goal_km`]). Past the
/// goal, by `x` metres along the route's last direction, it is the loop round the block less
/// `x`: overshooting the goal costs in the reward what reaching it earned, as in CARLA, where
/// the planner then routes the car round the block.
fn distance_to_goal_m(path: &Polyline, s: f32, p: Vec2, goal: Vec2, loop_m: Option<f32>) -> f32 {
    let rest = path.length() - s;
    if p.distance(goal) < SUCCESS_RADIUS_M {
        return 0.0;
    }
    if rest > 1e-3 {
        return rest.max(0.0);
    }
    let past = (p - goal).dot(path.tangent_at(path.length()));
    match (past > 0.0, loop_m) {
        (false, _) => 0.0,
        (true, Some(round)) => (round - past).max(0.0),
        (true, None) => past,
    }
}

/// The least distance from `goal` to the path through `points` (the segments between them, so
/// that a car passing the goal between two steps counts as near as it came), and the step
/// whose segment came that near (segment `i` is driven by step `i + 1`; 0 for a single point).
fn closest_approach(points: &[Vec2], goal: Vec2) -> (f32, u32) {
    match points {
        [] => (f32::INFINITY, 0),
        [only] => (only.distance(goal), 0),
        _ => points
            .windows(2)
            .enumerate()
            .map(|(i, w)| (segment_distance(goal, w[0], w[1]).0, i as u32 + 1))
            .fold(
                (f32::INFINITY, 0),
                |best, d| if d.0 < best.0 { d } else { best },
            ),
    }
}

struct Episode {
    spec: EpisodeSpec,
    route: Route,
    goal: Vec2,
    /// The way round the block from the goal back to it, m (`None`: no lane leads back).
    goal_loop_m: Option<f32>,
    time_limit_s: f32,
    vehicle: Vehicle,
    m: Measurements,
    s_hint: f32,
    traffic: Traffic,
    seed: u64,
    offroad: Vec<f32>,
    otherlane: Vec<f32>,
    lane_offsets: Vec<f32>,
    collisions: [usize; 3],
    /// The last step that touched something ([`COLLISION_MERGE_STEPS`]).
    last_contact: Option<u32>,
    return_: f32,
    outcome: Option<Outcome>,
    trajectory: Vec<Vec2>,
    pull: f32,
    play: f32,
    rng: rand_chacha::ChaCha8Rng,
}

impl Episode {
    /// What draws this step's rain streaks: a frame is a pure function of the moment it shows.
    fn rain_seed(&self) -> u64 {
        self.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ self.m.step as u64
    }
}

pub struct Env {
    cfg: EnvConfig,
    town: Arc<Town>,
    look: Look,
    renderer: Option<Renderer>,
    frame: Frame,
    seg: Option<SegFrame>,
    actors: Vec<ActorBox>,
    scratch: Vec<Vec2>,
    ep: Option<Episode>,
}

impl Env {
    pub fn new(cfg: EnvConfig) -> Result<Env, SimError> {
        if !(0.0..1.0).contains(&cfg.camera_height_jitter) {
            return Err(SimError::BadJitter {
                what: "camera height",
                value: cfg.camera_height_jitter,
            });
        }
        if !(0.0..1.0).contains(&cfg.material_jitter) {
            return Err(SimError::BadJitter {
                what: "material",
                value: cfg.material_jitter,
            });
        }
        if !(0.0..=1.0).contains(&cfg.pavement_blend) {
            return Err(SimError::BadProbability {
                what: "pavement blend towards the asphalt",
                value: cfg.pavement_blend,
            });
        }
        let renderer = cfg.camera.as_ref().map(Renderer::new).transpose()?;
        let (w, h) = cfg.camera.as_ref().map_or((0, 0), |c| (c.width, c.height));
        Ok(Env {
            town: Town::variant(cfg.town, cfg.town_variant),
            look: cfg.weather.look(),
            renderer,
            frame: Frame::new(w, h),
            seg: cfg.segmentation.then(|| SegFrame::new(w, h)),
            actors: Vec::new(),
            scratch: Vec::new(),
            ep: None,
            cfg,
        })
    }

    pub fn config(&self) -> &EnvConfig {
        &self.cfg
    }
    pub fn town(&self) -> &Arc<Town> {
        &self.town
    }

    /// Changes the weather for the following episodes.
    pub fn set_weather(&mut self, weather: Weather) {
        self.cfg.weather = weather;
        self.look = weather.look();
    }

    /// Starts an episode. `seed` draws everything random in it (traffic, rain streaks).
    pub fn reset(&mut self, spec: EpisodeSpec, seed: u64) -> Result<&Frame, SimError> {
        let route = self.town.plan(spec.start, spec.goal)?;
        let start = self.town.spawn_point(spec.start)?.pose;
        let goal = self.town.spawn_point(spec.goal)?.pose.position;
        let route_km = route.length_m() / 1000.0;
        let goal_loop_m = self.town.loop_length(spec.goal)?;
        let vehicle = Vehicle::new(start, self.cfg.vehicle);
        let traffic = Traffic::spawn(&self.town, spec.traffic, start.position, seed);
        self.mount_camera(seed)?;
        self.dress_town(seed);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x57ee_c0de);
        let pull = self.cfg.steering_pull * rng.random_range(-1.0f32..=1.0);
        let mut ep = Episode {
            spec,
            time_limit_s: route_km / 10.0 * 3600.0 + 10.0,
            goal,
            goal_loop_m,
            vehicle,
            m: Measurements::default(),
            s_hint: 0.0,
            traffic,
            seed,
            offroad: Vec::new(),
            otherlane: Vec::new(),
            lane_offsets: Vec::new(),
            collisions: [0; 3],
            last_contact: None,
            return_: 0.0,
            outcome: None,
            trajectory: vec![start.position],
            route,
            pull,
            play: 0.0,
            rng,
        };
        ep.m = self.measure(&mut ep, None);
        ep.offroad.push(ep.m.offroad);
        ep.otherlane.push(ep.m.otherlane);
        ep.lane_offsets.push(ep.m.lane_offset_m.abs());
        self.ep = Some(ep);
        self.render();
        Ok(&self.frame)
    }

    /// Puts the camera at this episode's height ([`EnvConfig::camera_height_jitter`]), drawn
    /// from a stream of its own so that the jitter leaves every other draw of the seed as it was.
    fn mount_camera(&mut self, seed: u64) -> Result<(), SimError> {
        let (Some(base), Some(renderer)) = (self.cfg.camera.as_ref(), self.renderer.as_ref())
        else {
            return Ok(());
        };
        let j = self.cfg.camera_height_jitter;
        if j == 0.0 {
            return Ok(());
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0xca3e_4a11_0000_0000);
        let height_m = base.height_m * (1.0 + j * rng.random_range(-1.0f32..=1.0));
        if renderer.config().height_m != height_m {
            self.renderer = Some(Renderer::new(&CameraConfig {
                height_m,
                ..base.clone()
            })?);
        }
        Ok(())
    }

    /// Draws this episode's material gains ([`EnvConfig::material_jitter`]) and pavement
    /// colour ([`EnvConfig::pavement_blend`]), each from a stream of its own, so that turning
    /// one on leaves the other's draws as they were.
    fn dress_town(&mut self, seed: u64) {
        let (j, blend) = (self.cfg.material_jitter, self.cfg.pavement_blend);
        let Some(renderer) = self.renderer.as_mut() else {
            return;
        };
        if j == 0.0 && blend == 0.0 {
            return;
        }
        use crate::town::Surface;
        let mut gains = crate::render::NO_MATERIAL_GAINS;
        if j > 0.0 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x7e47_a1e5_0000_0000);
            for g in gains.iter_mut().flatten() {
                *g = 1.0 + j * rng.random_range(-1.0f32..=1.0);
            }
            // Lanes and junctions are one asphalt.
            gains[Surface::Junction as usize] = gains[Surface::Lane as usize];
        }
        if blend > 0.0 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x9a7e_b1e0_0000_0000);
            let u = rng.random_range(0.0..=blend);
            let st = &self.town.style;
            let pavement = &mut gains[Surface::Sidewalk as usize];
            for ((gain, &pave), &asphalt) in pavement.iter_mut().zip(&st.sidewalk).zip(&st.asphalt)
            {
                let (pave, asphalt) = (f32::from(pave).max(1.0), f32::from(asphalt));
                *gain *= ((1.0 - u) * pave + u * asphalt) / pave;
            }
        }
        renderer.set_material_gains(gains);
    }

    /// The camera as mounted for the current episode.
    pub fn camera(&self) -> Option<&CameraConfig> {
        self.renderer.as_ref().map(Renderer::config)
    }

    fn measure(&mut self, ep: &mut Episode, prev: Option<&Measurements>) -> Measurements {
        let v = &ep.vehicle;
        let fp = v.footprint();
        let (offroad, otherlane, building) =
            footprint_fractions(&self.town.ground, &fp, &mut self.scratch);
        let path = &ep.route.path;
        let pr = path.project_window(v.pose.position, ep.s_hint - 10.0, ep.s_hint + 30.0);
        ep.s_hint = pr.s;
        let mut m = prev.copied().unwrap_or_default();
        m.collision = None;
        let kind = if building {
            Some(CollisionKind::Other)
        } else {
            ep.traffic.collision(&fp)
        };
        if let Some(kind) = kind {
            let intensity = v.params.mass_kg * v.speed.max(0.1);
            m.collision = Some(Collision { kind, intensity });
            match kind {
                CollisionKind::Vehicle => m.collision_vehicles += intensity,
                CollisionKind::Pedestrian => m.collision_pedestrians += intensity,
                CollisionKind::Other => m.collision_other += intensity,
            }
        }
        if let Some(p) = prev {
            m.step = p.step + 1;
            m.time_s = m.step as f32 * DT;
            m.distance_travelled_m =
                p.distance_travelled_m + p.pose.position.distance(v.pose.position);
        }
        m.pose = v.pose;
        m.speed_kmh = v.speed * 3.6;
        m.route_progress_m = pr.s;
        m.distance_to_goal_km =
            distance_to_goal_m(path, pr.s, v.pose.position, ep.goal, ep.goal_loop_m) / 1000.0;
        m.goal_distance_m = v.pose.position.distance(ep.goal);
        m.offroad = offroad;
        m.otherlane = otherlane;
        m.lane_offset_m = pr.lateral;
        m.heading_error_rad = crate::geom::wrap_angle(v.pose.yaw - path.tangent_at(pr.s).angle());
        m.command = crate::command::command_at(&ep.route, pr.s);
        m
    }

    fn render(&mut self) {
        let (Some(r), Some(ep)) = (self.renderer.as_mut(), self.ep.as_ref()) else {
            return;
        };
        ep.traffic.actors(&mut self.actors);
        let noise = ep.rain_seed();
        r.render(
            &self.town,
            &self.look,
            ep.m.pose,
            &self.actors,
            noise,
            &mut self.frame,
            self.seg.as_mut(),
        );
    }

    /// The camera's view of this very moment in another weather: the same pose, traffic and
    /// rain seed, drawn in `weather`'s light, the episode left as it is. A frame is a pure
    /// function of what it shows, so this tells what the light alone changes in it.
    /// `None` when no camera is mounted or no episode has started.
    pub fn view_in(&mut self, weather: Weather) -> Option<Frame> {
        let (Some(r), Some(ep)) = (self.renderer.as_mut(), self.ep.as_ref()) else {
            return None;
        };
        ep.traffic.actors(&mut self.actors);
        let noise = ep.rain_seed();
        let mut frame = Frame::new(self.frame.width, self.frame.height);
        r.render(
            &self.town,
            &weather.look(),
            ep.m.pose,
            &self.actors,
            noise,
            &mut frame,
            None,
        );
        Some(frame)
    }

    /// Advances the episode by one 0.1 s step.
    pub fn step(&mut self, action: Action) -> Result<StepResult, SimError> {
        let action = action.validated()?;
        let mut ep = self.ep.take().ok_or(SimError::EpisodeNotRunning)?;
        if ep.outcome.is_some() {
            self.ep = Some(ep);
            return Err(SimError::EpisodeNotRunning);
        }
        // Ornstein-Uhlenbeck play: reverts to zero within about a second.
        let kick: f32 = ep.rng.random_range(-1.0..=1.0);
        ep.play += -0.5 * ep.play + self.cfg.steering_play * 0.8 * kick;
        let applied = Action {
            steer: (action.steer + ep.pull + ep.play).clamp(-1.0, 1.0),
            ..action
        };
        let before = ep.vehicle;
        ep.vehicle.step(applied, self.cfg.weather.grip());
        let fp = ep.vehicle.footprint();
        ep.traffic.step(&self.town, &fp, ep.vehicle.speed, DT);
        let prev = ep.m;
        let mut m = self.measure(&mut ep, Some(&prev));
        if m.collision.is_some() && !self.cfg.end_on_collision {
            // What the car hit stops it where it was: it cannot drive through a house, a car
            // or a person, and, with no reverse gear, a car against a wall stays there.
            let hit = m;
            ep.vehicle = Vehicle {
                speed: 0.0,
                ..before
            };
            m = self.measure(&mut ep, Some(&prev));
            m.collision = hit.collision;
            m.collision_vehicles = hit.collision_vehicles;
            m.collision_pedestrians = hit.collision_pedestrians;
            m.collision_other = hit.collision_other;
        }
        let reward = self.cfg.reward.reward(&prev, &m);
        ep.return_ += reward;
        ep.offroad.push(m.offroad);
        ep.otherlane.push(m.otherlane);
        ep.lane_offsets.push(m.lane_offset_m.abs());
        ep.trajectory.push(m.pose.position);
        if let Some(c) = m.collision {
            if ep
                .last_contact
                .is_none_or(|at| m.step > at + COLLISION_MERGE_STEPS)
            {
                ep.collisions[c.kind as usize] += 1;
            }
            ep.last_contact = Some(m.step);
        }
        let outcome = if m.goal_distance_m < SUCCESS_RADIUS_M {
            Some(Outcome::Success)
        } else if let (Some(c), true) = (m.collision, self.cfg.end_on_collision) {
            Some(Outcome::Collision(c.kind))
        } else if m.time_s >= ep.time_limit_s {
            Some(Outcome::TimeOut)
        } else {
            None
        };
        ep.outcome = outcome;
        ep.m = m;
        self.ep = Some(ep);
        self.render();
        Ok(StepResult {
            reward,
            terminated: matches!(outcome, Some(Outcome::Success | Outcome::Collision(_))),
            truncated: outcome == Some(Outcome::TimeOut),
            outcome,
            measurements: m,
        })
    }

    /// The camera frame of the current state (empty when the camera is off).
    pub fn frame(&self) -> &Frame {
        &self.frame
    }
    pub fn segmentation(&self) -> Option<&SegFrame> {
        self.seg.as_ref()
    }
    pub fn measurements(&self) -> Option<&Measurements> {
        self.ep.as_ref().map(|e| &e.m)
    }
    pub fn route(&self) -> Option<&Route> {
        self.ep.as_ref().map(|e| &e.route)
    }
    pub fn vehicle(&self) -> Option<&Vehicle> {
        self.ep.as_ref().map(|e| &e.vehicle)
    }
    pub fn traffic(&self) -> Option<&Traffic> {
        self.ep.as_ref().map(|e| &e.traffic)
    }
    pub fn trajectory(&self) -> &[Vec2] {
        self.ep.as_ref().map_or(&[], |e| &e.trajectory)
    }
    pub fn done(&self) -> bool {
        self.ep.as_ref().is_none_or(|e| e.outcome.is_some())
    }

    /// The episode so far in the benchmark's terms.
    pub fn summary(&self) -> Option<EpisodeSummary> {
        let ep = self.ep.as_ref()?;
        let (closest_to_goal_m, closest_to_goal_step) = closest_approach(&ep.trajectory, ep.goal);
        // lane_offsets[k] is the offset after step k + 1.
        let lane_offset_at_closest_m = closest_to_goal_step
            .checked_sub(1)
            .and_then(|k| ep.lane_offsets.get(k as usize).copied())
            .unwrap_or(0.0);
        Some(EpisodeSummary {
            spec: ep.spec,
            outcome: ep.outcome,
            success: ep.outcome == Some(Outcome::Success),
            steps: ep.m.step,
            time_s: ep.m.time_s,
            return_: ep.return_,
            route_km: ep.route.length_m() / 1000.0,
            final_distance_km: ep.m.distance_to_goal_km,
            km_driven: ep.m.distance_travelled_m / 1000.0,
            offroad_infractions: count_infractions(&ep.offroad, OFFROAD_THRESHOLD),
            otherlane_infractions: count_infractions(&ep.otherlane, OTHERLANE_THRESHOLD),
            collisions_other: ep.collisions[CollisionKind::Other as usize],
            collisions_vehicles: ep.collisions[CollisionKind::Vehicle as usize],
            collisions_pedestrians: ep.collisions[CollisionKind::Pedestrian as usize],
            mean_lane_offset_m: ep.lane_offsets.iter().sum::<f32>()
                / ep.lane_offsets.len().max(1) as f32,
            max_lane_offset_m: ep.lane_offsets.iter().copied().fold(0.0, f32::max),
            closest_to_goal_m,
            closest_to_goal_step,
            lane_offset_at_closest_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_distance_to_the_goal_is_the_route_ahead_then_the_way_round() {
        let path = Polyline::new(vec![Vec2::new(0.0, 0.0), Vec2::new(50.0, 0.0)]);
        let goal = Vec2::new(50.0, 0.0);
        let d = |s, x, y, round| distance_to_goal_m(&path, s, Vec2::new(x, y), goal, round);
        assert_eq!(d(10.0, 10.0, 0.5, Some(300.0)), 40.0);
        // Within the success radius the goal is reached, even just past it.
        assert_eq!(d(50.0, 51.0, 0.5, Some(300.0)), 0.0);
        // Level with the goal but 3 m off: not past it yet.
        assert_eq!(d(50.0, 50.0, 3.0, Some(300.0)), 0.0);
        // Past it, 3 m off: round the block, less what it drove on.
        assert_eq!(d(50.0, 54.0, 3.0, Some(300.0)), 296.0);
        // With no way back, the distance grows as the car drives away.
        assert_eq!(d(50.0, 54.0, 3.0, None), 4.0);
    }

    #[test]
    fn the_closest_approach_to_the_goal_counts_between_steps() {
        // Steps 10 m apart pass 3 m beside the goal, level with it between two steps.
        let path = [
            Vec2::new(0.0, 3.0),
            Vec2::new(10.0, 3.0),
            Vec2::new(20.0, 3.0),
        ];
        let goal = Vec2::new(5.0, 0.0);
        let (d, step) = closest_approach(&path, goal);
        assert!((d - 3.0).abs() < 1e-5);
        assert_eq!(step, 1);
        // Level with the second segment: the second step came nearest.
        let (d, step) = closest_approach(&path, Vec2::new(16.0, 1.0));
        assert!((d - 2.0).abs() < 1e-5);
        assert_eq!(step, 2);
        assert_eq!(closest_approach(&path[..1], goal), (34.0f32.sqrt(), 0));
        assert_eq!(closest_approach(&[], goal), (f32::INFINITY, 0));
    }
}
