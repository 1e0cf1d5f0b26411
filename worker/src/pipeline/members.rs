//! An ensemble's members scored one by one beside their average, so that a run says whether
//! averaging the controllers beat the controllers it averaged.

use crate::evaluate::{Evaluation, PAPER_STRAIGHT};
use sim::Weather;
use sim::benchmark::{Condition, Task};
use std::fmt::Write;

/// Straight's success (%) per condition, as Markdown: the paper's, each member's, the members'
/// mean and the average controller's. Conditions the average was not evaluated in are left out.
pub fn members_table(members: &[(String, Evaluation)], average: &Evaluation) -> String {
    let mut s = String::from("| condition | paper |");
    for (name, _) in members {
        let _ = write!(s, " {name} |");
    }
    s += " members' mean | average |\n|---|---|";
    s += &"---|".repeat(members.len() + 2);
    s.push('\n');
    // The paper table's order: training, then the paper's three conditions.
    let rows = std::iter::once((Condition::Training, "-".to_string())).chain(
        PAPER_STRAIGHT
            .iter()
            .map(|(c, [.., paper])| (*c, format!("{paper:.0}"))),
    );
    for (c, paper) in rows {
        let Some(avg) = average.success_rate(Task::Straight, c) else {
            continue;
        };
        let _ = write!(s, "| {} | {paper} |", c.name());
        let rates: Vec<Option<f32>> = members
            .iter()
            .map(|(_, e)| e.success_rate(Task::Straight, c))
            .collect();
        for r in &rates {
            let _ = write!(s, " {} |", r.map_or("-".to_string(), percent));
        }
        let mean = rates
            .iter()
            .copied()
            .collect::<Option<Vec<f32>>>()
            .map(|v| v.iter().sum::<f32>() / v.len() as f32);
        let _ = writeln!(
            s,
            " {} | {} |",
            mean.map_or("-".to_string(), |m| format!("{:.1}", 100.0 * m)),
            percent(avg)
        );
    }
    s
}

/// Straight's successes per condition and weather, as Markdown: `successes/episodes` for each
/// member and the average, so that a run shows where in the new town its members part ways
/// (Town02's sunsets, on the paper preset scaled). Rows follow the average's evaluation.
pub fn weathers_table(members: &[(String, Evaluation)], average: &Evaluation) -> String {
    let mut s = String::from("| condition | weather |");
    for (name, _) in members {
        let _ = write!(s, " {name} |");
    }
    s += " average |\n|---|---|";
    s += &"---|".repeat(members.len() + 1);
    s.push('\n');
    let counts = |e: &Evaluation, c: Condition, w: Weather| {
        e.results
            .iter()
            .find(|r| r.task == Task::Straight && r.condition == c)
            .and_then(|r| r.per_weather.iter().find(|(rw, _)| *rw == w))
            .map_or("-".to_string(), |(_, a)| {
                format!("{}/{}", a.successes, a.episodes)
            })
    };
    for r in average.results.iter().filter(|r| r.task == Task::Straight) {
        for (w, _) in &r.per_weather {
            let _ = write!(s, "| {} | {w} |", r.condition.name());
            for (_, e) in members {
                let _ = write!(s, " {} |", counts(e, r.condition, *w));
            }
            let _ = writeln!(s, " {} |", counts(average, r.condition, *w));
        }
    }
    s
}

fn percent(rate: f32) -> String {
    format!("{:.0}", 100.0 * rate)
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::benchmark::{Aggregate, ConditionResult};

    /// An evaluation of Straight in the new town whose ClearNoon and ClearSunset episodes
    /// succeeded this many times of 25.
    fn by_weather(noon: usize, sunset: usize) -> Evaluation {
        let of_25 = |successes| Aggregate {
            episodes: 25,
            successes,
            ..Aggregate::default()
        };
        Evaluation {
            results: vec![ConditionResult {
                task: Task::Straight,
                condition: Condition::NewTown,
                per_weather: vec![
                    (Weather::CLEAR_NOON, of_25(noon)),
                    (Weather::CLEAR_SUNSET, of_25(sunset)),
                ],
                all: of_25(noon + sunset),
            }],
            episodes: Vec::new(),
        }
    }

    #[test]
    fn the_weathers_table_counts_each_weathers_successes() {
        let members = [
            ("evolution".to_string(), by_weather(23, 20)),
            ("evolution-2".to_string(), by_weather(25, 1)),
        ];
        let table = weathers_table(&members, &by_weather(24, 7));
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(
            lines[0],
            "| condition | weather | evolution | evolution-2 | average |"
        );
        assert_eq!(lines[1], "|---|---|---|---|---|");
        assert_eq!(
            lines[2],
            "| new-town | ClearNoon (1) | 23/25 | 25/25 | 24/25 |"
        );
        assert_eq!(
            lines[3],
            "| new-town | ClearSunset (8) | 20/25 | 1/25 | 7/25 |"
        );
        assert_eq!(lines.len(), 4, "{table}");
    }

    /// An evaluation of Straight in training and the new town with these success rates.
    fn scored(training: f32, new_town: f32) -> Evaluation {
        let result = |condition, success_rate| ConditionResult {
            task: Task::Straight,
            condition,
            per_weather: Vec::new(),
            all: Aggregate {
                success_rate,
                ..Aggregate::default()
            },
        };
        Evaluation {
            results: vec![
                result(Condition::Training, training),
                result(Condition::NewTown, new_town),
            ],
            episodes: Vec::new(),
        }
    }

    #[test]
    fn the_table_puts_each_member_beside_their_mean_and_average() {
        let members = [
            ("evolution".to_string(), scored(0.92, 0.68)),
            ("evolution-2".to_string(), scored(0.84, 0.57)),
        ];
        let table = members_table(&members, &scored(0.88, 0.60));
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(
            lines[0],
            "| condition | paper | evolution | evolution-2 | members' mean | average |"
        );
        assert_eq!(lines[1], "|---|---|---|---|---|---|");
        assert_eq!(lines[2], "| training | - | 92 | 84 | 88.0 | 88 |");
        assert_eq!(lines[3], "| new-town | 98 | 68 | 57 | 62.5 | 60 |");
        // The weathers were not evaluated: no rows of dashes for them.
        assert_eq!(lines.len(), 4, "{table}");
    }
}
