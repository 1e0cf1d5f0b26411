// Scratch: dumps many frames and segmentations to one file, to compare renderers bit for bit.
use sim::*;
use std::io::Write;
fn main() {
    let out = std::env::args().nth(1).unwrap();
    let mut f = std::io::BufWriter::new(std::fs::File::create(out).unwrap());
    for town in [TownId::Town01, TownId::Town02] {
        for (si, (w, h)) in [(64usize, 64usize), (128, 128), (96, 72)]
            .into_iter()
            .enumerate()
        {
            for weather in Weather::all() {
                let mut env = Env::new(EnvConfig {
                    town,
                    weather,
                    camera: Some(CameraConfig::sized(w, h)),
                    segmentation: true,
                    material_jitter: if si == 2 { 0.3 } else { 0.0 },
                    camera_height_jitter: if si == 2 { 0.1 } else { 0.0 },
                    ..EnvConfig::default()
                })
                .unwrap();
                let poses = sim::benchmark::poses(town, Task::NavigationDynamic);
                let mut expert = Expert::new(NoiseConfig::OFF, 3);
                for p in 0..3 {
                    let (start, goal) = poses[(p * 7 + weather.id() as usize) % poses.len()];
                    env.reset(
                        EpisodeSpec {
                            start,
                            goal,
                            traffic: Default::default(),
                        },
                        p as u64 + 11,
                    )
                    .unwrap();
                    for s in 0..80 {
                        if env.done() {
                            break;
                        }
                        let a = expert.act(&env).applied;
                        env.step(a).unwrap();
                        if s % 8 == 0 {
                            f.write_all(&env.frame().rgb).unwrap();
                            f.write_all(&env.segmentation().unwrap().classes).unwrap();
                        }
                    }
                }
            }
        }
    }
}
