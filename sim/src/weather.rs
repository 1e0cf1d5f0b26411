//! Weather: CARLA's fifteen presets by id and name, and what each does to the picture.
//!
//! A preset sets cloudiness, rain, road wetness, puddles, the sun's altitude and fog; the
//! renderer turns those into sky colours, sun colour and angle, reflections on wet ground, rain
//! streaks and reduced visibility. The benchmark's training weathers are 1, 3, 6 and 8; its test
//! weathers, 4 and 14, are never seen in training.

use crate::error::SimError;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// A CARLA weather preset (CARLA 0.8 ids).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct Weather(u8);

struct Preset {
    name: &'static str,
    cloudiness: f32,
    rain: f32,
    wetness: f32,
    puddles: f32,
    sun_altitude_deg: f32,
}

const fn p(
    name: &'static str,
    cloudiness: f32,
    rain: f32,
    wetness: f32,
    puddles: f32,
    sun: f32,
) -> Preset {
    Preset {
        name,
        cloudiness,
        rain,
        wetness,
        puddles,
        sun_altitude_deg: sun,
    }
}

const PRESETS: [Preset; 15] = [
    p("Default", 0.15, 0.0, 0.0, 0.0, 70.0),
    p("ClearNoon", 0.15, 0.0, 0.0, 0.0, 70.0),
    p("CloudyNoon", 0.8, 0.0, 0.0, 0.0, 70.0),
    p("WetNoon", 0.2, 0.0, 0.65, 0.25, 70.0),
    p("WetCloudyNoon", 0.8, 0.0, 0.65, 0.25, 70.0),
    p("MidRainyNoon", 0.8, 0.5, 0.8, 0.5, 70.0),
    p("HardRainNoon", 0.95, 1.0, 1.0, 0.9, 70.0),
    p("SoftRainNoon", 0.7, 0.3, 0.55, 0.3, 70.0),
    p("ClearSunset", 0.15, 0.0, 0.0, 0.0, 8.0),
    p("CloudySunset", 0.8, 0.0, 0.0, 0.0, 8.0),
    p("WetSunset", 0.2, 0.0, 0.65, 0.25, 8.0),
    p("WetCloudySunset", 0.8, 0.0, 0.65, 0.25, 8.0),
    p("MidRainSunset", 0.8, 0.5, 0.8, 0.5, 8.0),
    p("HardRainSunset", 0.95, 1.0, 1.0, 0.9, 8.0),
    p("SoftRainSunset", 0.7, 0.3, 0.55, 0.3, 8.0),
];

impl Weather {
    pub const CLEAR_NOON: Weather = Weather(1);
    pub const WET_NOON: Weather = Weather(3);
    pub const WET_CLOUDY_NOON: Weather = Weather(4);
    pub const HARD_RAIN_NOON: Weather = Weather(6);
    pub const CLEAR_SUNSET: Weather = Weather(8);
    pub const SOFT_RAIN_SUNSET: Weather = Weather(14);
    /// The benchmark's training weathers.
    pub const TRAIN: [Weather; 4] = [Weather(1), Weather(3), Weather(6), Weather(8)];
    /// The benchmark's test weathers, never seen in training.
    pub const TEST: [Weather; 2] = [Weather(4), Weather(14)];

    pub fn from_id(id: u8) -> Result<Weather, SimError> {
        if (id as usize) < PRESETS.len() {
            Ok(Weather(id))
        } else {
            Err(SimError::UnknownWeather(id.to_string()))
        }
    }
    pub fn all() -> impl Iterator<Item = Weather> {
        (0..PRESETS.len() as u8).map(Weather)
    }
    pub fn id(self) -> u8 {
        self.0
    }
    pub fn name(self) -> &'static str {
        PRESETS[self.0 as usize].name
    }
    fn preset(self) -> &'static Preset {
        &PRESETS[self.0 as usize]
    }
    pub fn cloudiness(self) -> f32 {
        self.preset().cloudiness
    }
    pub fn rain(self) -> f32 {
        self.preset().rain
    }
    pub fn wetness(self) -> f32 {
        self.preset().wetness
    }
    /// Grip of the road as a fraction of dry asphalt's: wet roads brake less hard.
    pub fn grip(self) -> f32 {
        1.0 - 0.3 * self.wetness()
    }

    /// What the weather does to light and colour, for the renderer.
    pub fn look(self) -> Look {
        let pr = self.preset();
        let alt = pr.sun_altitude_deg.to_radians();
        let warm = ((pr.sun_altitude_deg - 5.0) / 40.0).clamp(0.0, 1.0);
        let mix3 = |a: [f32; 3], b: [f32; 3], t: f32| [0, 1, 2].map(|i| a[i] + (b[i] - a[i]) * t);
        let sun_colour = mix3([1.0, 0.55, 0.30], [1.0, 0.96, 0.88], warm);
        let clear_zenith = mix3([0.22, 0.26, 0.50], [0.28, 0.48, 0.86], warm);
        let clear_horizon = mix3([0.98, 0.58, 0.36], [0.72, 0.82, 0.94], warm);
        let grey = mix3([0.42, 0.38, 0.40], [0.62, 0.64, 0.67], warm);
        let c = pr.cloudiness;
        let dark = 1.0 - 0.35 * pr.rain;
        let sky_zenith = mix3(clear_zenith, grey, c).map(|v| v * dark);
        let sky_horizon =
            mix3(clear_horizon, mix3(grey, [0.8, 0.8, 0.82], 0.3), c).map(|v| v * dark);
        let direct = (1.0 - 0.85 * c) * (0.35 + 0.65 * alt.sin());
        let ambient =
            mix3([0.30, 0.30, 0.36], [0.48, 0.48, 0.50], c).map(|v| v * dark * (0.6 + 0.4 * warm));
        let azimuth = 0.9f32; // the sun stands in the north-east, so shading differs per street
        Look {
            sun_dir: [
                alt.cos() * azimuth.cos(),
                alt.cos() * azimuth.sin(),
                alt.sin(),
            ],
            sun_colour: sun_colour.map(|v| v * direct),
            ambient,
            sky_zenith,
            sky_horizon,
            fog_colour: mix3(sky_horizon, [0.55, 0.57, 0.6], 0.5 * pr.rain),
            fog_density: 0.003 + 0.02 * pr.rain + 0.002 * c,
            wetness: pr.wetness,
            puddles: pr.puddles,
            rain: pr.rain,
            cloudiness: c,
            sun_glow: (1.0 - c) * (1.0 - warm * 0.6),
        }
    }
}

/// Light and colour derived from a weather preset (linear RGB, 0..1).
#[derive(Clone, Debug)]
pub struct Look {
    pub sun_dir: [f32; 3],
    pub sun_colour: [f32; 3],
    pub ambient: [f32; 3],
    pub sky_zenith: [f32; 3],
    pub sky_horizon: [f32; 3],
    pub fog_colour: [f32; 3],
    pub fog_density: f32,
    pub wetness: f32,
    pub puddles: f32,
    pub rain: f32,
    pub cloudiness: f32,
    pub sun_glow: f32,
}

impl fmt::Display for Weather {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({})", self.name(), self.0)
    }
}

impl FromStr for Weather {
    type Err = SimError;
    /// Parses a preset id ("14") or name ("SoftRainSunset", case-insensitive).
    fn from_str(s: &str) -> Result<Weather, SimError> {
        if let Ok(id) = s.trim().parse::<u8>() {
            return Weather::from_id(id);
        }
        Weather::all()
            .find(|w| w.name().eq_ignore_ascii_case(s.trim()))
            .ok_or_else(|| SimError::UnknownWeather(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_by_id_and_name() {
        assert_eq!(Weather::from_id(14).unwrap().name(), "SoftRainSunset");
        assert_eq!(
            "wetcloudynoon".parse::<Weather>().unwrap(),
            Weather::WET_CLOUDY_NOON
        );
        assert_eq!("6".parse::<Weather>().unwrap(), Weather::HARD_RAIN_NOON);
        assert!(Weather::from_id(15).is_err());
        assert!(
            "Snow"
                .parse::<Weather>()
                .unwrap_err()
                .to_string()
                .contains("'Snow'")
        );
        assert_eq!(Weather::all().count(), 15);
    }
}
