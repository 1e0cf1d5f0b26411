//! A PNG of the fitness curve (best fitness per generation), for a quick look at a run.
//! Drawn without text, so no font is needed on the machine: x is the generation, y the best
//! fitness (log scale when all values are positive, e.g. textbook functions).

use anyhow::{Result, anyhow};
use plotters::prelude::*;
use std::path::Path;

pub fn draw(path: &Path, best_per_generation: &[f64], maximize: bool) -> Result<()> {
    if best_per_generation.is_empty() {
        return Ok(());
    }
    let log = !maximize && best_per_generation.iter().all(|v| *v > 0.0);
    let ys: Vec<f64> = best_per_generation
        .iter()
        .map(|v| if log { v.log10() } else { *v })
        .collect();
    let (lo, hi) = ys
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), v| (lo.min(*v), hi.max(*v)));
    let pad = ((hi - lo) * 0.05).max(1e-9);
    // The encoder picks the format from the extension, so the temporary name ends in .png too.
    let name = path
        .file_name()
        .map_or("plot".into(), |n| n.to_string_lossy().into_owned());
    let tmp = path.with_file_name(format!(".{name}.tmp.png"));
    {
        let root = BitMapBackend::new(&tmp, (800, 500)).into_drawing_area();
        let err = |e: DrawingAreaErrorKind<_>| anyhow!("drawing {}: {e:?}", path.display());
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .margin(20)
            .build_cartesian_2d(0f64..(ys.len().max(2) - 1) as f64, (lo - pad)..(hi + pad))
            .map_err(err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .disable_y_mesh()
            .x_labels(0)
            .y_labels(0)
            .draw()
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(
                ys.iter().enumerate().map(|(i, y)| (i as f64, *y)),
                BLUE.stroke_width(2),
            ))
            .map_err(err)?;
        root.present().map_err(err)?;
    }
    std::fs::rename(&tmp, path)?;
    Ok(())
}
