//! Per-stage wall-clock timings, kept in stage order and serialized as a JSON object.

use std::time::Instant;

/// Ordered `(stage, milliseconds)` pairs.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Timings(pub Vec<(String, f64)>);

impl Timings {
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds `ms` to `stage` (creating it at the end if new).
    pub fn add(&mut self, stage: &str, ms: f64) {
        match self.0.iter_mut().find(|(s, _)| s == stage) {
            Some((_, v)) => *v += ms,
            None => self.0.push((stage.to_string(), ms)),
        }
    }

    /// Runs `f`, recording its duration under `stage`.
    pub fn time<T>(&mut self, stage: &str, f: impl FnOnce() -> T) -> T {
        let t = Instant::now();
        let out = f();
        self.add(stage, t.elapsed().as_secs_f64() * 1e3);
        out
    }

    pub fn get(&self, stage: &str) -> Option<f64> {
        self.0.iter().find(|(s, _)| s == stage).map(|(_, v)| *v)
    }

    pub fn total(&self) -> f64 {
        self.0.iter().map(|(_, v)| v).sum()
    }

    /// Appends every stage of `other` (summing stages present in both).
    pub fn extend(&mut self, other: &Timings) {
        for (s, v) in &other.0 {
            self.add(s, *v);
        }
    }
}

impl serde::Serialize for Timings {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        use serde::ser::SerializeMap;
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            map.serialize_entry(k, v)?;
        }
        map.end()
    }
}
