//! A digest of 2,700 frames and their segmentations: both towns, every weather, three camera
//! sizes (one with camera height and material jitter), the expert driving among traffic.
//! Run it before and after a change to the renderer: the same digest means the same pixels.
//! `cargo run --release -p sim --example frame_digest [FILE]` also writes the raw bytes to FILE,
//! for `cmp` to say where two renderers differ.
use sim::{CameraConfig, Env, EnvConfig, EpisodeSpec, Expert, NoiseConfig, Task, TownId, Weather};
use std::io::Write;

/// FNV-1a, 64 bits: enough to tell two frame sets apart, with no dependency.
struct Fnv(u64);

impl Fnv {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ b as u64).wrapping_mul(0x100_0000_01b3);
        }
    }
}

fn main() -> anyhow::Result<()> {
    let mut raw = match std::env::args().nth(1) {
        Some(path) => Some(std::io::BufWriter::new(std::fs::File::create(path)?)),
        None => None,
    };
    let mut all = Fnv(0xcbf2_9ce4_8422_2325);
    let mut frames = 0;
    for town in [TownId::Town01, TownId::Town02] {
        for (k, (w, h)) in [(64, 64), (128, 128), (96, 72)].into_iter().enumerate() {
            let jitter = if k == 2 { 0.1 } else { 0.0 };
            for weather in Weather::all() {
                let mut env = Env::new(EnvConfig {
                    town,
                    weather,
                    camera: Some(CameraConfig::sized(w, h)),
                    segmentation: true,
                    material_jitter: 3.0 * jitter,
                    camera_height_jitter: jitter,
                    ..EnvConfig::default()
                })?;
                let poses = sim::benchmark::poses(town, Task::NavigationDynamic);
                let mut expert = Expert::new(NoiseConfig::OFF, 3);
                for episode in 0..3 {
                    let (start, goal) = poses[(episode * 7 + weather.id() as usize) % poses.len()];
                    let spec = EpisodeSpec {
                        start,
                        goal,
                        traffic: Default::default(),
                    };
                    env.reset(spec, episode as u64 + 11)?;
                    for step in 0..80 {
                        if env.done() {
                            break;
                        }
                        env.step(expert.act(&env).applied)?;
                        if step % 8 == 0 {
                            let rgb = &env.frame().rgb;
                            let seg = &env.segmentation().expect("segmentation is on").classes;
                            all.write(rgb);
                            all.write(seg);
                            if let Some(raw) = raw.as_mut() {
                                raw.write_all(rgb)?;
                                raw.write_all(seg)?;
                            }
                            frames += 1;
                        }
                    }
                }
            }
        }
    }
    println!("frames {frames}");
    println!("digest {:016x}", all.0);
    Ok(())
}
