//! The six conditions of md4all's world.
use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Condition {
    DayClear,
    Night,
    DayRain,
    NightRain,
    Fog,
    Snow,
}

impl Condition {
    pub const ALL: [Condition; 6] =
        [Self::DayClear, Self::Night, Self::DayRain, Self::NightRain, Self::Fog, Self::Snow];
    /// The adverse conditions (everything but the easy day-clear).
    pub const ADVERSE: [Condition; 5] = [Self::Night, Self::DayRain, Self::NightRain, Self::Fog, Self::Snow];

    pub fn name(self) -> &'static str {
        match self {
            Self::DayClear => "day-clear",
            Self::Night => "night",
            Self::DayRain => "day-rain",
            Self::NightRain => "night-rain",
            Self::Fog => "fog",
            Self::Snow => "snow",
        }
    }

    /// Night-time illumination (selects md4all's night normalization statistics).
    pub fn is_night(self) -> bool {
        matches!(self, Self::Night | Self::NightRain)
    }

    pub fn is_rain(self) -> bool {
        matches!(self, Self::DayRain | Self::NightRain)
    }
}

impl fmt::Display for Condition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, thiserror::Error)]
#[error("unknown condition '{0}': use day-clear, night, day-rain, night-rain, fog or snow (rain = day-rain)")]
pub struct UnknownCondition(pub String);

impl FromStr for Condition {
    type Err = UnknownCondition;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim().to_ascii_lowercase().replace('_', "-");
        Ok(match s.as_str() {
            "day-clear" | "day" | "clear" => Self::DayClear,
            "night" | "night-clear" => Self::Night,
            "day-rain" | "rain" => Self::DayRain,
            "night-rain" => Self::NightRain,
            "fog" => Self::Fog,
            "snow" => Self::Snow,
            _ => return Err(UnknownCondition(s)),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for c in Condition::ALL {
            assert_eq!(c.name().parse::<Condition>().unwrap(), c);
            assert_eq!(serde_json::to_string(&c).unwrap(), format!("\"{}\"", c.name()));
        }
        assert_eq!("rain".parse::<Condition>().unwrap(), Condition::DayRain);
        assert!("hail".parse::<Condition>().is_err());
    }
}
