//! Approaches side by side: the reports of several evaluations, each naming its approach
//! (`"approach"` in its `results.json`), as one table of success per task and condition, in
//! Markdown and JSON, with Wilson's 95 % interval. Every row is measured in this simulator;
//! CARLA's published numbers stay in their own, labelled table in each report.

use super::Evaluation;
use anyhow::{Result, ensure};
use serde::{Deserialize, Serialize};
use sim::benchmark::{Condition, Task};
use std::path::Path;

/// One approach on one task in one condition.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ComparisonRow {
    pub approach: String,
    pub task: Task,
    pub condition: Condition,
    pub episodes: usize,
    /// Goals reached by CoRL2017's rule (a collision does not end the episode), the rule of
    /// CARLA's published numbers.
    pub successes: usize,
    pub success_rate: f32,
    /// Wilson's 95 % interval of `success_rate`.
    pub interval_95: [f32; 2],
    /// Goals reached with no collision on the way (the paper's rule).
    pub paper_rule_successes: usize,
}

/// The rows of `evals`, in their order, each approach's tasks and conditions as it evaluated
/// them. Two evaluations that name one approach are refused: their rows could not be told apart.
pub fn rows(evals: &[Evaluation]) -> Result<Vec<ComparisonRow>> {
    let mut out = Vec::new();
    for (i, e) in evals.iter().enumerate() {
        ensure!(
            evals[..i].iter().all(|x| x.approach != e.approach),
            "two reports name the approach {:?}: compare one report per approach",
            e.approach
        );
        out.extend(e.results.iter().map(|r| ComparisonRow {
            approach: e.approach.clone(),
            task: r.task,
            condition: r.condition,
            episodes: r.all.episodes,
            successes: r.all.corl2017_successes,
            success_rate: r.all.corl2017_success_rate,
            interval_95: r.all.corl2017_success_interval_95,
            paper_rule_successes: r.all.successes,
        }));
    }
    Ok(out)
}

/// A table per task: a row per approach, a column per condition, each cell the success % by
/// CoRL2017's rule, the paper's rule's in brackets, and the interval.
pub fn markdown(rows: &[ComparisonRow]) -> String {
    let pct = |x: f32| (x * 100.0).round() as i32;
    let mut s = String::from(
        "Measured in our simulator. Success %, CoRL2017's rule (a collision does not end the \
         episode), in brackets the paper's (it does), then Wilson's 95 % interval.\n",
    );
    for task in Task::ALL {
        let of_task: Vec<&ComparisonRow> = rows.iter().filter(|r| r.task == task).collect();
        if of_task.is_empty() {
            continue;
        }
        s += &format!(
            "\n## {}\n\n| approach | training | new weather | new town | new town & weather |\n|---|---|---|---|---|\n",
            task.name()
        );
        let mut approaches: Vec<&str> = Vec::new();
        for r in &of_task {
            if !approaches.contains(&r.approach.as_str()) {
                approaches.push(&r.approach);
            }
        }
        for a in approaches {
            let cells: Vec<String> = Condition::ALL
                .iter()
                .map(
                    |&c| match of_task.iter().find(|r| r.approach == a && r.condition == c) {
                        Some(r) => format!(
                            "{} ({}), {}-{}",
                            pct(r.success_rate),
                            pct(r.paper_rule_successes as f32 / r.episodes.max(1) as f32),
                            pct(r.interval_95[0]),
                            pct(r.interval_95[1])
                        ),
                        None => "-".to_string(),
                    },
                )
                .collect();
            s += &format!("| {a} | {} |\n", cells.join(" | "));
        }
    }
    s
}

/// Writes `comparison.json` (the rows) and `comparison.md` (the tables) into `dir`.
pub fn write(rows: &[ComparisonRow], dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    support::write_json(&dir.join("comparison.json"), &rows)?;
    std::fs::write(dir.join("comparison.md"), markdown(rows))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::benchmark::{Aggregate, ConditionResult, Z_95, wilson_interval};

    fn eval(approach: &str, task: Task, corl: usize, paper: usize) -> Evaluation {
        let all = Aggregate {
            episodes: 50,
            successes: paper,
            corl2017_successes: corl,
            corl2017_success_rate: corl as f32 / 50.0,
            corl2017_success_interval_95: wilson_interval(corl, 50, Z_95),
            ..Aggregate::default()
        };
        Evaluation {
            approach: approach.to_string(),
            results: vec![ConditionResult {
                task,
                condition: Condition::NewTownWeather,
                per_weather: Vec::new(),
                all,
            }],
            episodes: Vec::new(),
            governor_kmh: None,
        }
    }

    #[test]
    fn each_approach_is_a_row_of_its_task_with_both_rules_and_the_interval() {
        let evals = [
            eval("MP", Task::OneTurn, 40, 35),
            eval("ours", Task::OneTurn, 45, 45),
        ];
        let table = rows(&evals).unwrap();
        assert_eq!(table.len(), 2);
        assert_eq!(
            (table[0].successes, table[0].paper_rule_successes),
            (40, 35)
        );
        let md = markdown(&table);
        let [lo, hi] = wilson_interval(40, 50, Z_95).map(|x| (x * 100.0).round() as i32);
        assert!(
            md.contains(&format!("| MP | - | - | - | 80 (70), {lo}-{hi} |")),
            "{md}"
        );
        assert!(
            md.contains("## one-turn") && !md.contains("## straight"),
            "{md}"
        );
        let twice = [
            eval("MP", Task::OneTurn, 1, 1),
            eval("MP", Task::Straight, 1, 1),
        ];
        let e = rows(&twice).unwrap_err().to_string();
        assert!(e.contains("two reports name the approach \"MP\""), "{e}");
    }
}
