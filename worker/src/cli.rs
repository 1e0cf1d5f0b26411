//! Command-line value parsers that both binaries (`worker`, `pipeline`) use.

/// A speed in km/h, as `--speed-limit` and `--speed-governor` take it: positive and finite.
pub fn kmh(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("'{s}' is not a positive speed in km/h")),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_speed_is_positive_and_finite() {
        assert_eq!(super::kmh("30"), Ok(30.0));
        for bad in ["0", "-5", "inf", "fast"] {
            let e = super::kmh(bad).unwrap_err();
            assert!(e.contains(&format!("'{bad}'")), "{e}");
        }
    }
}
