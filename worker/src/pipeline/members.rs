//! An ensemble's members scored one by one beside their average, so that a run says whether
//! averaging the controllers beat the controllers it averaged, and which members the average
//! keeps when it keeps those that drove the validation town best.

use crate::evaluate::{Evaluation, PAPER_STRAIGHT};
use crate::validation::Validation;
use sim::Weather;
use sim::benchmark::{Condition, Task};
use std::fmt::Write;

/// One member of an ensemble, as scored.
pub struct Member {
    pub name: String,
    pub eval: Evaluation,
    pub validation: Validation,
    /// Whether the average keeps it.
    pub chosen: bool,
}

/// Straight's success (%) per condition, as Markdown: the paper's, each member's, the members'
/// mean and the average controller's, with the validation town's row after training's. Members
/// the average leaves out are unmarked, the ones it keeps marked `*`, when it leaves any out.
/// Conditions the average was not evaluated in are left out.
pub fn members_table(members: &[Member], average: &Evaluation, validation: &Validation) -> String {
    let some_left_out = members.iter().any(|m| !m.chosen);
    let names: Vec<String> = members
        .iter()
        .map(|m| match (some_left_out, m.chosen) {
            (true, true) => format!("{} *", m.name),
            _ => m.name.clone(),
        })
        .collect();
    let mut s = header(
        &["condition", "paper"],
        &names,
        &["members' mean", "average"],
    );
    let row = |s: &mut String, label: &str, paper: &str, rates: &[Option<f32>], avg: f32| {
        let _ = write!(s, "| {label} | {paper} |");
        for r in rates {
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
    };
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
        let rates: Vec<Option<f32>> = members
            .iter()
            .map(|m| m.eval.success_rate(Task::Straight, c))
            .collect();
        row(&mut s, c.name(), &paper, &rates, avg);
        if c == Condition::Training {
            let rates: Vec<Option<f32>> =
                members.iter().map(|m| Some(m.validation.score())).collect();
            row(
                &mut s,
                "validation (Town01 copies)",
                "-",
                &rates,
                validation.score(),
            );
        }
    }
    if some_left_out {
        let kept = members.iter().filter(|m| m.chosen).count();
        let _ = writeln!(
            s,
            "\n\\* averaged: the {kept} of {} members that drove the validation copies best",
            members.len()
        );
    }
    s
}

/// Straight's successes per condition and weather, as Markdown: `successes/episodes` for each
/// member and the average, so that a run shows where in the new town its members part ways
/// (Town02's sunsets, on the paper preset scaled). Rows follow the average's evaluation.
pub fn weathers_table(members: &[Member], average: &Evaluation) -> String {
    let names: Vec<String> = members.iter().map(|m| m.name.clone()).collect();
    let mut s = header(&["condition", "weather"], &names, &["average"]);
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
            for m in members {
                let _ = write!(s, " {} |", counts(&m.eval, r.condition, *w));
            }
            let _ = writeln!(s, " {} |", counts(average, r.condition, *w));
        }
    }
    s
}

/// A Markdown table's header and rule: the `first` columns, one per member, then the `last`.
fn header(first: &[&str], members: &[String], last: &[&str]) -> String {
    let names: Vec<&str> = first
        .iter()
        .copied()
        .chain(members.iter().map(String::as_str))
        .chain(last.iter().copied())
        .collect();
    format!(
        "| {} |\n|{}\n",
        names.join(" | "),
        "---|".repeat(names.len())
    )
}

fn percent(rate: f32) -> String {
    format!("{:.0}", 100.0 * rate)
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::benchmark::{Aggregate, ConditionResult};

    fn validated(successes: usize, offset: f32) -> Validation {
        Validation::of_25(successes, offset)
    }

    fn member(name: &str, eval: Evaluation, validation: Validation, chosen: bool) -> Member {
        Member {
            name: name.into(),
            eval,
            validation,
            chosen,
        }
    }

    /// Straight's result in `condition`: `all` over it, and its weathers' counts.
    fn result(
        condition: Condition,
        all: Aggregate,
        per_weather: Vec<(Weather, Aggregate)>,
    ) -> ConditionResult {
        ConditionResult {
            task: Task::Straight,
            condition,
            per_weather,
            all,
        }
    }

    fn straight(results: Vec<ConditionResult>) -> Evaluation {
        Evaluation {
            approach: crate::evaluate::OURS.to_string(),
            results,
            episodes: Vec::new(),
            governor_kmh: None,
        }
    }

    fn rate(success_rate: f32) -> Aggregate {
        Aggregate {
            success_rate,
            ..Aggregate::default()
        }
    }

    fn of_25(successes: usize) -> Aggregate {
        Aggregate {
            episodes: 25,
            successes,
            ..Aggregate::default()
        }
    }

    /// Straight in training and the new town with these success rates, no weathers.
    fn scored(training: f32, new_town: f32) -> Evaluation {
        straight(vec![
            result(Condition::Training, rate(training), Vec::new()),
            result(Condition::NewTown, rate(new_town), Vec::new()),
        ])
    }

    /// Straight in the new town, its ClearNoon and ClearSunset succeeding this often of 25.
    fn by_weather(noon: usize, sunset: usize) -> Evaluation {
        let weathers = vec![
            (Weather::CLEAR_NOON, of_25(noon)),
            (Weather::CLEAR_SUNSET, of_25(sunset)),
        ];
        straight(vec![result(
            Condition::NewTown,
            of_25(noon + sunset),
            weathers,
        )])
    }

    #[test]
    fn the_table_puts_each_member_beside_their_mean_and_average() {
        let members = [
            member("evolution", scored(0.92, 0.68), validated(20, 0.3), true),
            member("evolution-2", scored(0.84, 0.57), validated(10, 0.5), true),
        ];
        // The weathers were not evaluated: no rows of dashes for them.
        assert_eq!(
            members_table(&members, &scored(0.88, 0.60), &validated(19, 0.4)),
            "| condition | paper | evolution | evolution-2 | members' mean | average |\n\
             |---|---|---|---|---|---|\n\
             | training | - | 92 | 84 | 88.0 | 88 |\n\
             | validation (Town01 copies) | - | 80 | 40 | 60.0 | 76 |\n\
             | new-town | 98 | 68 | 57 | 62.5 | 60 |\n"
        );
        // An average of some of them marks those it keeps.
        let members = [
            member("evolution", scored(0.92, 0.68), validated(20, 0.3), true),
            member("evolution-2", scored(0.84, 0.57), validated(10, 0.5), false),
        ];
        let table = members_table(&members, &scored(0.92, 0.68), &validated(20, 0.3));
        assert!(
            table.starts_with("| condition | paper | evolution * | evolution-2 | members' mean"),
            "{table}"
        );
        assert!(
            table.ends_with(
                "\n\n\\* averaged: the 1 of 2 members that drove the validation copies best\n"
            ),
            "{table}"
        );
    }

    #[test]
    fn the_weathers_table_counts_each_weathers_successes() {
        let members = [
            member("evolution", by_weather(23, 20), validated(25, 0.2), true),
            member("evolution-2", by_weather(25, 1), validated(25, 0.2), true),
        ];
        assert_eq!(
            weathers_table(&members, &by_weather(24, 7)),
            "| condition | weather | evolution | evolution-2 | average |\n\
             |---|---|---|---|---|\n\
             | new-town | ClearNoon (1) | 23/25 | 25/25 | 24/25 |\n\
             | new-town | ClearSunset (8) | 20/25 | 1/25 | 7/25 |\n"
        );
    }
}
