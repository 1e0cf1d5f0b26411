//! The route planner's high-level command, as CARLA 0.8 gives it: follow the lane, or turn
//! left, turn right or go straight at the next junction.
//!
//! # When it changes
//!
//! The command names the next junction's turn from [`COMMAND_DISTANCE_M`] before the junction's
//! edge until the car has crossed it, and is "follow the lane" everywhere else. It is read from
//! the planned route and the car's progress along it ([`crate::Measurements::route_progress_m`]),
//! so a car that leaves its route hears the route's commands still, as a satnav that does not
//! re-plan (CARLA's planner would re-plan; a car off its route here no longer progresses and
//! times out, so the difference never turns a failure into a success).
//!
//! # Why 20 metres
//!
//! The expert cruises at 28 km/h (7.8 m/s) and turns at 14 km/h. Told 20 m before the junction
//! (2.6 s at cruising speed), a driver has room to brake to turning speed (7.6 m at 3 m/s²) and
//! to aim its pure pursuit (7 m ahead at cruising speed) into the turn before the junction's
//! edge, with 5 m to spare for a second's reaction. Much earlier, and the command would hang
//! over a whole block of Town02's shorter roads; much later, and a car at speed would reach the
//! junction before it could slow down.

use crate::town::{Route, Turn};
use serde::{Deserialize, Serialize};

/// How far before a junction's edge the command names the turn there, m (see the module docs).
pub const COMMAND_DISTANCE_M: f32 = 20.0;

/// What the planner tells the car to do next.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Command {
    #[default]
    LaneFollow,
    Left,
    Right,
    Straight,
}

impl Command {
    /// Every command, in the order of [`Command::index`].
    pub const ALL: [Command; 4] = [
        Command::LaneFollow,
        Command::Left,
        Command::Right,
        Command::Straight,
    ];

    /// 0 to 3: lane follow, left, right, straight (a conditional controller's branch).
    pub fn index(self) -> usize {
        self as usize
    }

    /// CARLA 0.8's number for it (2 lane follow, 3 left, 4 right, 5 straight), as CIL's data
    /// sets record it.
    pub fn carla_code(self) -> u8 {
        self as u8 + 2
    }

    pub fn name(self) -> &'static str {
        match self {
            Command::LaneFollow => "follow lane",
            Command::Left => "turn left",
            Command::Right => "turn right",
            Command::Straight => "go straight",
        }
    }

    fn of_turn(turn: Turn) -> Command {
        match turn {
            Turn::Left => Command::Left,
            Turn::Right => Command::Right,
            Turn::Straight => Command::Straight,
        }
    }
}

impl std::fmt::Display for Command {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The command for a car `progress_m` along `route` (see the module docs).
pub fn command_at(route: &Route, progress_m: f32) -> Command {
    // The first junction not yet crossed; the ones behind no longer matter.
    match route.crossings.iter().find(|c| c.end_m > progress_m) {
        Some(c) if progress_m >= c.start_m - COMMAND_DISTANCE_M => Command::of_turn(c.turn),
        _ => Command::LaneFollow,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::town::{Town, TownId};

    /// A Town01 route whose junctions are crossed with exactly these turns.
    fn route_with(turns: &[Turn]) -> Route {
        let t = Town::get(TownId::Town01);
        let n = t.spawn_points().len();
        (0..n)
            .flat_map(|a| (0..n).map(move |b| (a, b)))
            .filter(|(a, b)| a != b)
            .filter_map(|(a, b)| t.plan(a, b).ok())
            .find(|r| {
                r.crossings.iter().map(|c| c.turn).collect::<Vec<_>>() == turns
                    && r.crossings[0].start_m > 2.0 * COMMAND_DISTANCE_M
            })
            .unwrap_or_else(|| panic!("Town01 has a route turning {turns:?}"))
    }

    /// The commands heard along a route, every half metre, with runs of one command merged.
    fn heard(route: &Route) -> Vec<(Command, f32, f32)> {
        let mut runs: Vec<(Command, f32, f32)> = Vec::new();
        let mut s = 0.0;
        while s <= route.length_m() {
            let c = command_at(route, s);
            match runs.last_mut() {
                Some(run) if run.0 == c => run.2 = s,
                _ => runs.push((c, s, s)),
            }
            s += 0.5;
        }
        runs
    }

    #[test]
    fn the_command_names_each_turn_from_20_m_before_its_junction_until_it_is_crossed() {
        for (turn, command) in [
            (Turn::Left, Command::Left),
            (Turn::Right, Command::Right),
            (Turn::Straight, Command::Straight),
        ] {
            let r = route_with(&[turn]);
            let c = r.crossings[0];
            let runs = heard(&r);
            assert_eq!(runs.len(), 3, "{turn:?}: {runs:?}");
            assert_eq!(runs[0].0, Command::LaneFollow);
            assert_eq!(runs[1].0, command, "{runs:?}");
            assert_eq!(runs[2].0, Command::LaneFollow);
            // It starts within a sample of 20 m before the connector and ends on leaving it.
            assert!((runs[1].1 - (c.start_m - COMMAND_DISTANCE_M)).abs() <= 0.5);
            assert!((runs[1].2 - c.end_m).abs() <= 0.5, "{runs:?} {c:?}");
            // A turn's connector bends by a quarter turn; going straight does not.
            let bend = r.path.turning(c.start_m, c.end_m).to_degrees();
            match turn {
                Turn::Straight => assert!(bend < 10.0, "{bend}"),
                _ => assert!((bend - 90.0).abs() < 10.0, "{bend}"),
            }
        }
    }

    #[test]
    fn a_left_is_a_left_on_the_ground() {
        // The heading after a left turn is a quarter turn counter-clockwise of the one before.
        for (turn, sign) in [(Turn::Left, 1.0), (Turn::Right, -1.0)] {
            let r = route_with(&[turn]);
            let c = r.crossings[0];
            let (before, after) = (r.path.tangent_at(c.start_m), r.path.tangent_at(c.end_m));
            assert!(before.cross(after) * sign > 0.9, "{turn:?}");
        }
    }

    #[test]
    fn a_route_with_several_junctions_hears_each_in_turn() {
        let r = route_with(&[Turn::Right, Turn::Straight, Turn::Left]);
        let commands: Vec<Command> = heard(&r)
            .into_iter()
            .map(|run| run.0)
            .filter(|&c| c != Command::LaneFollow)
            .collect();
        assert_eq!(
            commands,
            [Command::Right, Command::Straight, Command::Left],
            "{:?}",
            heard(&r)
        );
    }

    #[test]
    fn codes_and_indices_are_carlas_and_the_branches() {
        let codes: Vec<u8> = Command::ALL.iter().map(|c| c.carla_code()).collect();
        assert_eq!(codes, [2, 3, 4, 5]);
        for (i, c) in Command::ALL.into_iter().enumerate() {
            assert_eq!(c.index(), i);
        }
    }
}
