//! Slot binding against the simulator: which object each slot holds, as the IoU of the
//! slot's patches with the object's patches on the encoder's patch grid.
//!
//! The simulator segmentation is pooled to the grid with the same `⌊y·grid/height⌋` mapping
//! the slot masks use (any render size works). The task objects are small — the 4 cm cube
//! covers ~80 pixels at 224², a third of one 16-px patch — so plain majority would erase
//! them: a patch belongs to the cube, the target cube or the goal when that object covers at
//! least [`MIN_OBJECT_SHARE`] of it (the larger if several do), otherwise to the class
//! covering most of it (robot, table, ground, background).

use crate::segmentation::{ObjectClass, SegmentationMap};

/// The classes a slot can bind to (background is the remainder).
pub const OBJECTS: [ObjectClass; 6] = [
    ObjectClass::Cube,
    ObjectClass::Target,
    ObjectClass::Goal,
    ObjectClass::Robot,
    ObjectClass::Table,
    ObjectClass::Ground,
];

/// Share of a patch a task object (cube, target, goal) must cover to own the patch.
pub const MIN_OBJECT_SHARE: f64 = 0.1;

/// The object class of each patch (see the module doc), row-major `grid × grid`.
pub fn pool_segmentation(
    seg: &[u16],
    width: u32,
    height: u32,
    grid: usize,
    map: &SegmentationMap,
) -> Vec<ObjectClass> {
    let (w, h) = (width as usize, height as usize);
    assert_eq!(seg.len(), w * h, "one id per pixel");
    let n = ObjectClass::ALL.len();
    let index = |c: ObjectClass| ObjectClass::ALL.iter().position(|x| *x == c).unwrap();
    let mut counts = vec![0u32; grid * grid * n];
    for y in 0..h {
        let row = y * grid / h;
        for x in 0..w {
            let class = match seg[y * w + x] {
                0 => ObjectClass::Background,
                id => map.get(id).map_or(ObjectClass::Other, |s| s.class),
            };
            counts[(row * grid + x * grid / w) * n + index(class)] += 1;
        }
    }
    let small = [ObjectClass::Cube, ObjectClass::Target, ObjectClass::Goal].map(index);
    counts
        .chunks(n)
        .map(|c| {
            let total: u32 = c.iter().sum();
            let task = small
                .iter()
                .copied()
                .filter(|&i| c[i] > 0 && c[i] as f64 >= MIN_OBJECT_SHARE * total as f64)
                .max_by_key(|&i| c[i]);
            let best = task.unwrap_or_else(|| {
                (0..n)
                    .max_by_key(|&i| (c[i], std::cmp::Reverse(i)))
                    .unwrap()
            });
            ObjectClass::ALL[best]
        })
        .collect()
}

/// IoU of every slot with every object of [`OBJECTS`] on one camera's patch grid.
#[derive(Clone, Debug, PartialEq)]
pub struct BindingTable {
    /// `iou[slot][object]`, objects in [`OBJECTS`] order.
    pub iou: Vec<[f64; OBJECTS.len()]>,
    /// Patches of each object (0: the object is not in view).
    pub object_patches: [usize; OBJECTS.len()],
}

impl BindingTable {
    /// From per-patch winning slots and per-patch object classes.
    pub fn new(winners: &[u32], labels: &[ObjectClass], slots: usize) -> BindingTable {
        assert_eq!(
            winners.len(),
            labels.len(),
            "one winner and one label per patch"
        );
        let mut object_patches = [0usize; OBJECTS.len()];
        for l in labels {
            if let Some(o) = OBJECTS.iter().position(|x| x == l) {
                object_patches[o] += 1;
            }
        }
        let iou = (0..slots)
            .map(|k| {
                let slot_patches = winners.iter().filter(|&&w| w as usize == k).count();
                std::array::from_fn(|o| {
                    let inter = winners
                        .iter()
                        .zip(labels)
                        .filter(|(w, l)| **w as usize == k && **l == OBJECTS[o])
                        .count();
                    let union = slot_patches + object_patches[o] - inter;
                    if union == 0 {
                        0.0
                    } else {
                        inter as f64 / union as f64
                    }
                })
            })
            .collect();
        BindingTable {
            iou,
            object_patches,
        }
    }

    /// The object slot `k` binds to (highest IoU) and that IoU; `None` when it overlaps nothing.
    pub fn bound_object(&self, k: usize) -> Option<(ObjectClass, f64)> {
        let row = &self.iou[k];
        let o = (0..OBJECTS.len()).max_by(|&a, &b| row[a].total_cmp(&row[b]))?;
        (row[o] > 0.0).then_some((OBJECTS[o], row[o]))
    }

    /// The slot that best holds `object` and its IoU; `None` when the object is not in view.
    pub fn best_slot(&self, object: ObjectClass) -> Option<(usize, f64)> {
        let o = OBJECTS.iter().position(|x| *x == object)?;
        if self.object_patches[o] == 0 {
            return None;
        }
        (0..self.iou.len())
            .map(|k| (k, self.iou[k][o]))
            .max_by(|a, b| a.1.total_cmp(&b.1))
    }
}

/// The cube counts as losing its slot when its best slot IoU falls below this while the arm
/// hides part of it (SPOT's slots are reassigned under occlusion: the paper's StackCube diagnosis).
pub const BINDING_LOSS_IOU: f64 = 0.3;
/// "Hidden by the arm": fewer visible cube pixels than this share of the most seen so far.
pub const OCCLUDED_SHARE: f64 = 0.6;

/// Tracks the cube's binding over an episode and reports the step it is lost.
#[derive(Clone, Debug, Default)]
pub struct BindingWatch {
    max_cube_pixels: usize,
    lost: bool,
}

impl BindingWatch {
    /// One step: the cube's visible pixels and its best slot IoU (`None`: not in view).
    /// Returns true on the step the binding is lost (once until it recovers).
    pub fn update(&mut self, cube_pixels: usize, best_iou: Option<f64>) -> bool {
        self.max_cube_pixels = self.max_cube_pixels.max(cube_pixels);
        let occluded = (cube_pixels as f64) < OCCLUDED_SHARE * self.max_cube_pixels as f64;
        let weak = best_iou.is_none_or(|iou| iou < BINDING_LOSS_IOU);
        let lost_now = occluded && weak && self.max_cube_pixels > 0;
        let event = lost_now && !self.lost;
        self.lost = lost_now;
        event
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::segmentation::Segment;

    fn map() -> SegmentationMap {
        SegmentationMap {
            segments: vec![
                Segment {
                    id: 5,
                    name: "cube".into(),
                    class: ObjectClass::Cube,
                },
                Segment {
                    id: 9,
                    name: "panda_link7".into(),
                    class: ObjectClass::Robot,
                },
            ],
        }
    }

    #[test]
    fn known_iou_on_a_synthetic_grid() {
        // 4×4 grid: the cube covers the top-left 2×2 patches, the robot the right column.
        use ObjectClass::{Background as B, Cube as C, Robot as R};
        let labels = [C, C, B, R, C, C, B, R, B, B, B, R, B, B, B, R];
        // Slot 0 holds 3 cube patches and 1 background patch; slot 1 the robot column; slot 2 the rest.
        let winners = [0, 0, 2, 1, 0, 2, 2, 1, 0, 2, 2, 1, 2, 2, 2, 1];
        let t = BindingTable::new(&winners, &labels, 3);
        let cube = OBJECTS.iter().position(|o| *o == C).unwrap();
        // slot 0: |S∩C| = 3, |S| = 4, |C| = 4 → 3 / 5.
        assert!((t.iou[0][cube] - 0.6).abs() < 1e-12);
        assert_eq!(t.bound_object(1), Some((R, 1.0)));
        assert_eq!(t.best_slot(C), Some((0, 0.6)));
        assert_eq!(t.best_slot(ObjectClass::Goal), None, "not in view");
    }

    #[test]
    fn pooling_keeps_small_task_objects_and_takes_the_majority_otherwise() {
        // 4×4 pixels, grid 2: patch (0,0) is 3/4 cube; patch (0,1) 1/4 robot (background
        // wins: the robot is not a small task object); patch (1,0) 1/4 cube (the cube owns
        // it); patch (1,1) all robot.
        let seg = [5, 5, 9, 0, 5, 0, 0, 0, 5, 0, 9, 9, 0, 0, 9, 9];
        let l = pool_segmentation(&seg, 4, 4, 2, &map());
        assert_eq!(
            l,
            [
                ObjectClass::Cube,
                ObjectClass::Background,
                ObjectClass::Cube,
                ObjectClass::Robot
            ]
        );
    }

    #[test]
    fn binding_loss_needs_occlusion_and_a_weak_slot() {
        let mut w = BindingWatch::default();
        assert!(!w.update(100, Some(0.8)));
        assert!(
            !w.update(100, Some(0.1)),
            "weak but fully visible: not an occlusion loss"
        );
        assert!(w.update(40, Some(0.1)), "hidden and weak: lost");
        assert!(!w.update(30, Some(0.1)), "reported once");
        assert!(!w.update(90, Some(0.7)));
        assert!(w.update(20, None), "lost again after recovering");
    }
}
