//! End-to-end: the built `slotscope` binary against real ManiSkill episodes, with the
//! `.rrd` files read back through Rerun's own `ChunkStore` and the `rerun` CLI.

#[path = "../support/mod.rs"]
mod support;

mod bridge;
mod demos;
mod errors;
mod eval;
mod features;
mod gui;
mod record;
mod replay;
mod study;
mod view;

use rerun::components::{AnnotationContext, ImageBuffer, ImageFormat, Position2D, TextLogLevel};
use slotscope::sim::{plan_expert, EnvId, Sim, SimConfig};
use slotscope_core::mask_stats;
use support::*;

const LAYOUT: &[&str] = &[
    "world",
    "world/cameras/base",
    "world/cameras/side",
    "world/cameras/base/rgb",
    "world/cameras/side/rgb",
    "world/cameras/base/segmentation",
    "world/cameras/side/segmentation",
    "world/cameras/base/goal",
    "world/cameras/side/goal",
    "world/goal",
    "world/tcp",
    "world/objects",
    "world/robot/skeleton",
    "world/robot/links",
    "world/robot/panda_link3/mesh",
    "world/robot/panda_hand",
    "robot/qpos/j1",
    "robot/qpos/j7",
    "robot/qpos/gripper",
    "policy/action/j1",
    "policy/action/gripper",
    "episode/tcp_to_goal",
    "episode/is_grasped",
    "episode/outcome",
];

/// Steps `actions` from `seed` through the bridge, letting `edit` change each action given
/// the observation before it, and returns the trace.
fn rollout(
    sim: &mut Sim,
    seed: u64,
    actions: &[[f32; 8]],
    mut edit: impl FnMut(usize, &slotscope_core::Observation, &mut [f32; 8]),
) -> slotscope_core::taxonomy::EpisodeTrace {
    let mut trace = slotscope_core::taxonomy::EpisodeTrace::new(seed);
    let mut obs = sim.reset(seed).unwrap();
    for (t, a) in actions.iter().enumerate() {
        let mut a = *a;
        edit(t, &obs, &mut a);
        obs = sim.step(&a).unwrap();
        trace.push(&a, &obs);
    }
    trace
}

/// The report's per-episode rows, without what may differ between runs of the same seeds.
fn episodes(report: &std::path::Path) -> Vec<serde_json::Value> {
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report.join("report.json")).unwrap())
            .unwrap();
    r["blocks"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|b| {
            let name = b["name"].clone();
            b["episodes"].as_array().unwrap().iter().map(move |e| {
                let mut e = e.clone();
                e["block"] = name.clone();
                e.as_object_mut().unwrap().remove("seconds"); // wall time
                e
            })
        })
        .collect()
}

/// Equal rows, floats within 1e-6 (a different thread count rounds differently).
fn same_rows(a: &[serde_json::Value], b: &[serde_json::Value]) {
    fn same(x: &serde_json::Value, y: &serde_json::Value) -> bool {
        match (x, y) {
            (serde_json::Value::Number(p), serde_json::Value::Number(q))
                if p.is_f64() || q.is_f64() =>
            {
                (p.as_f64().unwrap() - q.as_f64().unwrap()).abs() <= 1e-6
            }
            (serde_json::Value::Object(p), serde_json::Value::Object(q)) => {
                p.len() == q.len() && p.iter().all(|(k, v)| q.get(k).is_some_and(|w| same(v, w)))
            }
            _ => x == y,
        }
    }
    assert!(
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| same(x, y)),
        "rows differ:\n{a:?}\n{b:?}"
    );
}
