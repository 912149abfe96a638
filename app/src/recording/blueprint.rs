//! The default viewer layout for an episode: both cameras and the 3D scene on top, the
//! robot, action and episode plots below, on the `step` timeline.

use rerun::blueprint::{
    BarChartView, Blueprint, BlueprintActivation, Horizontal, Spatial2DView, Spatial3DView,
    TensorView, TextDocumentView, TextLogView, TimePanel, TimeSeriesView, Vertical,
};
use rerun::RecordingStream;
use slotscope_core::encoders::EncoderKind;

pub fn send(
    rec: &RecordingStream,
    info: &slotscope_core::EpisodeInfo,
) -> rerun::RecordingStreamResult<()> {
    let compare = &info.compare;
    let with_slots = encoder_kind(info).is_some_and(|k| k.has_slots());
    let top = Horizontal::new([
        Spatial2DView::new("base camera")
            .with_origin("world/cameras/base")
            .into(),
        Spatial2DView::new("side camera")
            .with_origin("world/cameras/side")
            .into(),
        Spatial3DView::new("world").with_origin("world").into(),
    ]);
    let mut plots: Vec<rerun::blueprint::ContainerLike> = vec![
        TimeSeriesView::new("joint positions")
            .with_origin("robot/qpos")
            .into(),
        TimeSeriesView::new("action")
            .with_origin("policy/action")
            .into(),
        TimeSeriesView::new("TCP→goal (m), grasp")
            .with_contents(["/episode/tcp_to_goal", "/episode/is_grasped"])
            .into(),
        Vertical::new([
            TextDocumentView::new("episode")
                .with_origin("episode/info")
                .into(),
            TextLogView::new("outcome").with_origin("episode").into(),
        ])
        .into(),
    ];
    if with_slots {
        plots.insert(
            0,
            Vertical::new([
                BarChartView::new("base: patches per slot")
                    .with_origin("slots/base/patch_counts")
                    .into(),
                BarChartView::new("side: patches per slot")
                    .with_origin("slots/side/patch_counts")
                    .into(),
            ])
            .into(),
        );
    }
    // Why it failed: where the policy looked, and how far it was from the expert.
    if info.with_policy {
        plots.push(
            BarChartView::new("policy attention (last block)")
                .with_origin("policy/attention/bars")
                .into(),
        );
    }
    if info.counterfactual {
        plots.push(
            Vertical::new([
                TimeSeriesView::new("divergence from the expert (rad)")
                    .with_contents(["/counterfactual/divergence"])
                    .into(),
                TimeSeriesView::new("j1: expert vs policy chunk")
                    .with_contents(["/counterfactual/expert/j1", "/counterfactual/policy/j1"])
                    .into(),
            ])
            .into(),
        );
    }
    let plots = Horizontal::new(plots);
    let mut rows: Vec<rerun::blueprint::ContainerLike> = vec![top.into()];
    let mut shares = vec![3.0];
    // The per-patch heat maps are tensors, which a 2D view does not draw: a tensor view each.
    let heat = heat_maps(info);
    if !heat.is_empty() {
        rows.push(
            Horizontal::new(
                info.cameras
                    .iter()
                    .map(|c| super::camera_entity(c))
                    .flat_map(|cam| {
                        heat.iter().map(move |(leaf, what)| {
                            TensorView::new(format!("{cam}: {what}"))
                                .with_origin(format!("world/cameras/{cam}/{leaf}"))
                                .into()
                        })
                    })
                    .collect::<Vec<rerun::blueprint::ContainerLike>>(),
            )
            .into(),
        );
        shares.push(2.0);
    }
    // `--compare`: one row per encoder, both cameras, the same frames side by side.
    for enc in compare {
        rows.push(
            Horizontal::new(["base", "side"].map(|cam| {
                Spatial2DView::new(format!("{enc}: {cam}"))
                    .with_origin(format!("compare/{enc}/cameras/{cam}"))
                    .into()
            }))
            .into(),
        );
        shares.push(2.0);
    }
    rows.push(plots.into());
    shares.push(2.0);
    Blueprint::new(Vertical::new(rows).with_row_shares(shares))
        .with_time_panel(TimePanel::new().with_timeline("step"))
        .send(
            rec,
            BlueprintActivation {
                make_active: true,
                make_default: true,
            },
        )
}

/// The 14×14 heat maps an episode logs per camera (`world/cameras/{cam}/{leaf}`), with their
/// titles: the pooled tokens' norms, DINO's CLS attention, and where the policy looked.
fn heat_maps(info: &slotscope_core::EpisodeInfo) -> Vec<(&'static str, &'static str)> {
    let Some(kind) = encoder_kind(info).filter(|k| k.needs_pixels()) else {
        return Vec::new();
    };
    let mut heat = Vec::new();
    if kind.pools_small_vit().is_some() {
        heat.push(("token_norm", "token norm"));
    }
    if kind.has_cls_attention() {
        heat.push(("cls_attention", "CLS attention"));
    }
    if info.with_policy {
        heat.push(("attention", "policy attention"));
    }
    heat
}

fn encoder_kind(info: &slotscope_core::EpisodeInfo) -> Option<EncoderKind> {
    info.encoder.as_deref().and_then(EncoderKind::parse)
}
