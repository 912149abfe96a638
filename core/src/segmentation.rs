//! Simulator segmentation ids, the objects behind them, and masks over them.

use serde::{Deserialize, Serialize};

/// The object classes the debugger names and colours.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ObjectClass {
    Background,
    /// The cube to pick (PickCube `cube`, StackCube `cubeA`).
    Cube,
    /// StackCube's base cube (`cubeB`).
    Target,
    /// PickCube's goal sphere (`goal_site`), when shown to the sensors.
    Goal,
    Robot,
    Table,
    Ground,
    Other,
}

impl ObjectClass {
    pub const ALL: [ObjectClass; 8] = [
        ObjectClass::Background,
        ObjectClass::Cube,
        ObjectClass::Target,
        ObjectClass::Goal,
        ObjectClass::Robot,
        ObjectClass::Table,
        ObjectClass::Ground,
        ObjectClass::Other,
    ];

    pub fn name(self) -> &'static str {
        match self {
            ObjectClass::Background => "background",
            ObjectClass::Cube => "cube",
            ObjectClass::Target => "target",
            ObjectClass::Goal => "goal",
            ObjectClass::Robot => "robot",
            ObjectClass::Table => "table",
            ObjectClass::Ground => "ground",
            ObjectClass::Other => "other",
        }
    }

    pub fn parse(s: &str) -> ObjectClass {
        ObjectClass::ALL
            .into_iter()
            .find(|c| c.name() == s)
            .unwrap_or(ObjectClass::Other)
    }

    /// A fixed colour per class (RGBA), so every recording reads the same.
    pub fn color(self) -> [u8; 4] {
        match self {
            ObjectClass::Background => [0, 0, 0, 0],
            ObjectClass::Cube => [230, 40, 40, 255],
            ObjectClass::Target => [40, 160, 230, 255],
            ObjectClass::Goal => [40, 220, 60, 255],
            ObjectClass::Robot => [240, 200, 40, 255],
            ObjectClass::Table => [150, 100, 60, 255],
            ObjectClass::Ground => [110, 110, 120, 255],
            ObjectClass::Other => [200, 80, 200, 255],
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Segment {
    pub id: u16,
    pub name: String,
    pub class: ObjectClass,
}

/// Simulator id → object. Ids change when ManiSkill reconfigures a scene, so they are
/// always looked up by name, never hard-coded.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SegmentationMap {
    pub segments: Vec<Segment>,
}

impl SegmentationMap {
    pub fn ids_of(&self, class: ObjectClass) -> Vec<u16> {
        self.segments
            .iter()
            .filter(|s| s.class == class)
            .map(|s| s.id)
            .collect()
    }

    pub fn get(&self, id: u16) -> Option<&Segment> {
        self.segments.iter().find(|s| s.id == id)
    }
}

/// Pixel-area statistics of the pixels whose id is in `ids`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MaskStats {
    pub pixels: usize,
    /// Centroid in pixel coordinates, pixel centres at +0.5 (the projection convention).
    pub centroid: [f64; 2],
}

/// The area and centroid of the mask `seg ∈ ids`; `None` when no pixel matches.
pub fn mask_stats(seg: &[u16], width: u32, ids: &[u16]) -> Option<MaskStats> {
    let w = width as usize;
    let (mut n, mut sx, mut sy) = (0usize, 0.0f64, 0.0f64);
    for (i, v) in seg.iter().enumerate() {
        if ids.contains(v) {
            n += 1;
            sx += (i % w) as f64 + 0.5;
            sy += (i / w) as f64 + 0.5;
        }
    }
    (n > 0).then(|| MaskStats {
        pixels: n,
        centroid: [sx / n as f64, sy / n as f64],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centroid_of_a_block() {
        // 4×3 image, ids 7 at (1,0),(2,0),(1,1),(2,1).
        let seg = [0, 7, 7, 0, 0, 7, 7, 0, 0, 0, 0, 0];
        let s = mask_stats(&seg, 4, &[7]).unwrap();
        assert_eq!(s.pixels, 4);
        assert_eq!(s.centroid, [2.0, 1.0]);
        assert!(mask_stats(&seg, 4, &[3]).is_none());
    }

    #[test]
    fn class_names_round_trip() {
        for c in ObjectClass::ALL {
            assert_eq!(ObjectClass::parse(c.name()), c);
        }
        assert_eq!(ObjectClass::parse("spaceship"), ObjectClass::Other);
    }
}
