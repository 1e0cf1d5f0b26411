//! The planner's command reaches the car: a driver that sees only the lanes and the commands,
//! never the route, completes One turn routes by following them, and fails the same routes when
//! it does otherwise at each junction.

use sim::town::{Polyline, Turn};
use sim::{Command, Env, EnvConfig, EpisodeSpec, Expert, NoiseConfig, Task, TownId};

/// Drives lane by lane with the expert's steering and speed; at a junction it takes the
/// connector the command names, or, when `contrary`, one that the command does not name.
struct CommandDriver {
    lane: usize,
    /// The connector chosen at the end of `lane`, once a command named one.
    through: Option<usize>,
    path: Polyline,
    s: f32,
    contrary: bool,
}

fn turn_of(c: Command) -> Option<Turn> {
    match c {
        Command::LaneFollow => None,
        Command::Left => Some(Turn::Left),
        Command::Right => Some(Turn::Right),
        Command::Straight => Some(Turn::Straight),
    }
}

impl CommandDriver {
    fn new(env: &Env, start: usize, contrary: bool) -> CommandDriver {
        let sp = env.town().spawn_points()[start];
        CommandDriver {
            lane: sp.lane,
            through: None,
            path: env.town().network.lanes[sp.lane].path.clone(),
            s: sp.s,
            contrary,
        }
    }

    fn act(&mut self, env: &Env, expert: &mut Expert) -> sim::Action {
        let net = &env.town().network;
        let m = env.measurements().unwrap();
        let lane_len = net.lanes[self.lane].path.length();
        if self.through.is_none()
            && let Some(turn) = turn_of(m.command)
        {
            let out = &net.lane_out[self.lane];
            let pick = out.iter().copied().find(|&c| {
                let named = net.connectors[c].turn == turn;
                named != self.contrary
            });
            if let Some(c) = pick {
                self.through = Some(c);
                self.path = net.lanes[self.lane].path.clone();
                self.path.extend(&net.connectors[c].path);
                self.path.extend(&net.lanes[net.connectors[c].to_lane].path);
            }
        }
        let p = m.pose.position;
        self.s = self.path.project_window(p, self.s - 10.0, self.s + 30.0).s;
        if let Some(c) = self.through {
            let crossed = lane_len + net.connectors[c].path.length();
            if self.s > crossed + 1.0 {
                self.lane = net.connectors[c].to_lane;
                self.through = None;
                self.path = net.lanes[self.lane].path.clone();
                self.s -= crossed;
            }
        }
        expert.act_along(env, &self.path, self.s).applied
    }
}

fn drive(start: usize, goal: usize, contrary: bool) -> (bool, Vec<Command>) {
    let mut env = Env::new(EnvConfig {
        camera: None,
        ..EnvConfig::default()
    })
    .unwrap();
    let spec = EpisodeSpec {
        start,
        goal,
        traffic: Default::default(),
    };
    env.reset(spec, 3).unwrap();
    let mut driver = CommandDriver::new(&env, start, contrary);
    let mut expert = Expert::new(NoiseConfig::OFF, 3);
    let mut heard = vec![Command::LaneFollow];
    while !env.done() {
        let a = driver.act(&env, &mut expert);
        let c = env.step(a).unwrap().measurements.command;
        if heard.last() != Some(&c) {
            heard.push(c);
        }
    }
    (env.summary().unwrap().success, heard)
}

#[test]
fn a_driver_that_follows_the_commands_completes_one_turn_routes_and_one_that_defies_them_fails() {
    let town = sim::Town::get(TownId::Town01);
    // The routes whose one turn is at a junction (the others turn where the road bends).
    let poses: Vec<(usize, usize)> = sim::benchmark::poses(TownId::Town01, Task::OneTurn)
        .iter()
        .copied()
        .filter(|&(a, b)| town.plan(a, b).unwrap().junction_turns == 1)
        .take(8)
        .collect();
    assert_eq!(poses.len(), 8);
    for (start, goal) in poses {
        let (success, heard) = drive(start, goal, false);
        assert!(success, "{start} -> {goal}, hearing {heard:?}");
        assert!(
            heard
                .iter()
                .any(|&c| c == Command::Left || c == Command::Right),
            "{start} -> {goal} heard no turn: {heard:?}"
        );
        let (success, heard) = drive(start, goal, true);
        assert!(!success, "{start} -> {goal} defying {heard:?}");
    }
}
