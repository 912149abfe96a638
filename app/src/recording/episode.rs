//! What one episode logs: the layout in the README's "Recording layout" table.

use super::{camera_entity, APP_ID};
use anyhow::Result;
use image::codecs::jpeg::JpegEncoder;
use rerun::{
    AnnotationContext, ChannelDatatype, EncodedImage, ImageFormat, MediaType, Pinhole, Points2D,
    Points3D, Quaternion, RecordingStream, RecordingStreamBuilder, Rgba32, Scalars,
    SegmentationImage, SeriesLines, TextLog, TextLogLevel, Transform3D, ViewCoordinates,
};
use slotscope_core::binding::{
    pool_segmentation, BindingTable, BindingWatch, BINDING_LOSS_IOU, OBJECTS,
};
use slotscope_core::mask_stats;
use slotscope_core::policy::goal::ApproxCalibration;
use slotscope_core::taxonomy::Classification;
use slotscope_core::{Action, CameraFrame, EpisodeInfo, ObjectClass, Observation};
use std::collections::HashMap;

/// JPEG quality for camera frames: small files, artefacts well below a patch (16 px).
const JPEG_QUALITY: u8 = 80;
/// Files: chunks of many steps (every chunk carries its own Arrow schema, so one chunk per
/// entity per step would be most of the file); `end()` flushes each episode regardless.
pub const FILE_BATCHING: rerun::log::ChunkBatcherConfig = rerun::log::ChunkBatcherConfig {
    flush_tick: std::time::Duration::from_secs(10),
    flush_num_bytes: 8 * 1024 * 1024,
    ..rerun::log::ChunkBatcherConfig::DEFAULT
};
use slotscope_core::slots::SLOT_COLORS;
pub(super) const JOINTS: [&str; 8] = ["j1", "j2", "j3", "j4", "j5", "j6", "j7", "gripper"];

/// What an encoder said about one camera image.
pub struct CameraEncoding {
    pub grid: usize,
    /// Slots per image (0 without slots).
    pub slots: usize,
    /// Per-patch winning slot (row-major), SPOT only.
    pub winners: Option<Vec<u32>>,
    /// Per slot, its soft mask over the patches (slot attention, sums to 1 per patch), SPOT only.
    pub soft_masks: Option<Vec<Vec<f32>>>,
    /// Patches won per slot, SPOT only.
    pub patch_counts: Option<Vec<u32>>,
    /// CLS→patch attention averaged over heads, DINO only.
    pub cls_attention: Option<Vec<f32>>,
    /// Per patch, the L2 norm of the pooled token covering it (`global`, `grid-4x4`, `dense`).
    pub token_norm: Option<Vec<f32>>,
}

/// How an episode ended.
#[derive(Clone, Debug, PartialEq)]
pub enum Outcome {
    Success { steps: u32 },
    Failure { steps: u32, reason: String },
    Interrupted { steps: u32 },
}

impl Outcome {
    pub fn text(&self) -> String {
        match self {
            Outcome::Success { steps } => format!("success after {steps} steps"),
            Outcome::Failure { steps, reason } => format!("failure after {steps} steps: {reason}"),
            Outcome::Interrupted { steps } => format!("interrupted after {steps} steps"),
        }
    }
}

/// One episode's recording stream.
pub struct EpisodeLog {
    pub(super) rec: RecordingStream,
    tcp_trail: Vec<[f32; 3]>,
    segmentation: slotscope_core::SegmentationMap,
    /// The approximate calibration, to show where the `2d-approx` goal token points.
    calibration: Option<ApproxCalibration>,
    /// Per camera: the cube's slot binding over the episode.
    binding: HashMap<String, BindingWatch>,
    /// Also log each slot's soft mask (`world/cameras/{cam}/slots/{k}`).
    soft_masks: bool,
    /// Also the attention of each head of the last block (`policy/attention_heads/{h}/…`).
    pub(super) attention_heads: bool,
    /// The links whose meshes are moved every step.
    pub(super) robot_meshes: Vec<slotscope_core::RobotMesh>,
}

impl EpisodeLog {
    /// Opens a recording for one episode (into `RrdFile::handle` or a [`super::Deferred`])
    /// and logs what never changes in it.
    pub fn begin(
        sink: Box<dyn rerun::sink::LogSink>,
        info: &EpisodeInfo,
        episode_index: u64,
        run_id: &str,
    ) -> Result<EpisodeLog> {
        Self::begin_with(vec![sink], info, episode_index, run_id, FILE_BATCHING)
    }

    /// [`EpisodeLog::begin`] into several sinks at once (a file and a live viewer), with
    /// another batching (a live viewer wants low latency).
    pub fn begin_with(
        sinks: Vec<Box<dyn rerun::sink::LogSink>>,
        info: &EpisodeInfo,
        episode_index: u64,
        run_id: &str,
        batching: rerun::log::ChunkBatcherConfig,
    ) -> Result<EpisodeLog> {
        let rec = RecordingStreamBuilder::new(APP_ID)
            .batcher_config(batching)
            .recording_id(format!("{}-seed{}-{run_id}", info.env_id, info.seed))
            .send_properties(true)
            .recording_name(format!(
                "{} seed {} ({})",
                info.env_id, info.seed, info.policy
            ))
            .set_sinks(sinks)?;
        // Reproducible files: no wall-clock timeline.
        rec.set_log_time_enabled(false);
        super::blueprint::send(&rec, info)?;
        rec.log_static("world", &ViewCoordinates::RIGHT_HAND_Z_UP())?;
        let classes: Vec<(u16, String, Rgba32)> = std::iter::once((
            0u16,
            "background".to_owned(),
            class_color(ObjectClass::Background),
        ))
        .chain(info.segmentation.segments.iter().map(|s| {
            let label = match s.class {
                ObjectClass::Robot | ObjectClass::Other => {
                    format!("{} ({})", s.class.name(), s.name)
                }
                _ => s.class.name().to_owned(),
            };
            (s.id, label, class_color(s.class))
        }))
        .collect();
        let context = AnnotationContext::new(
            classes
                .iter()
                .map(|(id, label, c)| (*id, label.as_str(), *c)),
        );
        rec.log_static("world/cameras", &context)?;
        rec.log_static("robot/qpos", &SeriesLines::new().with_names(JOINTS))?;
        // Slot overlays: slot k is class k + 1 under world/cameras/{cam}/slots.
        let slot_classes: Vec<(u16, String, Rgba32)> =
            std::iter::once((0u16, "background".to_owned(), Rgba32::TRANSPARENT))
                .chain(SLOT_COLORS.iter().enumerate().map(|(k, c)| {
                    (
                        slotscope_core::slots::slot_class_id(k),
                        format!("slot {k}"),
                        Rgba32::from_rgb(c[0], c[1], c[2]),
                    )
                }))
                .collect();
        for cam in &info.cameras {
            rec.log_static(
                format!("world/cameras/{}/slots", camera_entity(cam)),
                &AnnotationContext::new(
                    slot_classes.iter().map(|(id, l, c)| (*id, l.as_str(), *c)),
                ),
            )?;
        }
        for enc in &info.compare {
            for cam in &info.cameras {
                rec.log_static(
                    format!("compare/{enc}/cameras/{}/slots", camera_entity(cam)),
                    &AnnotationContext::new(
                        slot_classes.iter().map(|(id, l, c)| (*id, l.as_str(), *c)),
                    ),
                )?;
            }
        }
        rec.log_static("policy/action", &SeriesLines::new().with_names(JOINTS))?;
        rec.log_static(
            "episode/info",
            &rerun::TextDocument::from_markdown(format!(
                "**{}**, seed {}, policy `{}` (episode {episode_index} of this file)",
                info.env_id, info.seed, info.policy
            )),
        )?;
        rec.set_time_sequence("episode", episode_index as i64);
        let slot_roots = std::iter::once("slots".to_owned())
            .chain(info.compare.iter().map(|e| format!("compare/{e}/slots")));
        for root in slot_roots {
            for cam in &info.cameras {
                for o in OBJECTS {
                    rec.log_static(
                        format!("{root}/{}/binding/{}", camera_entity(cam), o.name()),
                        &SeriesLines::new().with_names((0..7).map(|k| format!("slot {k}"))),
                    )?;
                }
            }
        }
        let log = EpisodeLog {
            rec,
            tcp_trail: Vec::new(),
            segmentation: info.segmentation.clone(),
            calibration: None,
            binding: HashMap::new(),
            soft_masks: false,
            attention_heads: false,
            robot_meshes: info.robot_meshes.clone(),
        };
        log.log_robot_meshes(&info.robot_meshes)?;
        Ok(log)
    }

    /// Also show where the `2d-approx` goal token points (`world/cameras/{cam}/goal_approx`).
    pub fn with_calibration(mut self, calibration: ApproxCalibration) -> Self {
        self.calibration = Some(calibration);
        self
    }

    /// Also log every slot's soft mask as its own toggleable overlay (7 more images per
    /// camera and step: off by default).
    pub fn with_soft_masks(mut self, on: bool) -> Self {
        self.soft_masks = on;
        self
    }

    /// Also log each head of the last block's attention (`record --attention-heads`).
    pub fn with_attention_heads(mut self, on: bool) -> Self {
        self.attention_heads = on;
        self
    }

    /// A line in `episode/events` at `step`.
    pub fn event(&self, step: u32, text: impl Into<String>) -> Result<()> {
        self.rec.set_time_sequence("step", step as i64);
        self.rec.log(
            "episode/events",
            &TextLog::new(text.into()).with_level(TextLogLevel::INFO),
        )?;
        Ok(())
    }

    /// Logs the observation at `step` and the action that will be taken from it, if any.
    pub fn log_step(
        &mut self,
        step: u32,
        obs: &Observation,
        action: Option<&Action>,
    ) -> Result<()> {
        let rec = &self.rec;
        rec.set_time_sequence("step", step as i64);
        rec.set_duration_secs("sim_time", step as f64 * 0.05);
        for cam in &obs.cameras {
            self.log_camera(cam, obs.goal, step == 0)?;
        }
        rec.log(
            "world/goal",
            &Points3D::new([obs.goal])
                .with_radii([0.025])
                .with_colors([class_color(ObjectClass::Goal)]),
        )?;
        self.log_scene(obs)?;
        self.tcp_trail.push(obs.tcp.p);
        rec.log(
            "world/tcp",
            &Points3D::new(self.tcp_trail.iter().copied()).with_radii([0.004]),
        )?;
        for (j, name) in JOINTS.iter().take(7).enumerate() {
            rec.log(
                format!("robot/qpos/{name}"),
                &Scalars::single(obs.qpos[j] as f64),
            )?;
        }
        rec.log(
            "robot/qpos/gripper",
            &Scalars::single(obs.gripper_width() as f64),
        )?;
        if let Some(a) = action {
            for (j, name) in JOINTS.iter().enumerate() {
                rec.log(
                    format!("policy/action/{name}"),
                    &Scalars::single(a[j] as f64),
                )?;
            }
        }
        rec.log("episode/tcp_to_goal", &Scalars::single(obs.tcp_to_goal()))?;
        rec.log(
            "episode/is_grasped",
            &Scalars::single(if obs.is_grasped { 1.0 } else { 0.0 }),
        )?;
        Ok(())
    }

    /// The encoder's view of one camera at `step`: per-patch slot winners over the image,
    /// the patch counts and the slot binding, or the DINO CLS→patch attention.
    pub fn log_encoding(
        &mut self,
        step: u32,
        cam: &CameraFrame,
        enc: &CameraEncoding,
    ) -> Result<()> {
        self.log_encoding_at("world/cameras", "slots", step, cam, enc)
    }

    /// Another encoder's view of the same frame under `compare/{encoder}/…`, with the camera
    /// image, so the viewer shows encoders side by side (`--compare`).
    pub fn log_compare(
        &mut self,
        encoder: &str,
        step: u32,
        cam: &CameraFrame,
        enc: &CameraEncoding,
    ) -> Result<()> {
        let cams = format!("compare/{encoder}/cameras");
        self.rec.set_time_sequence("step", step as i64);
        self.rec.log(
            format!("{cams}/{}/rgb", camera_entity(&cam.name)),
            &EncodedImage::from_file_contents(jpeg(cam)?).with_media_type(MediaType::JPEG),
        )?;
        self.log_encoding_at(&cams, &format!("compare/{encoder}/slots"), step, cam, enc)
    }

    fn log_encoding_at(
        &mut self,
        cams: &str,
        slots: &str,
        step: u32,
        cam: &CameraFrame,
        enc: &CameraEncoding,
    ) -> Result<()> {
        self.rec.set_time_sequence("step", step as i64);
        let name = camera_entity(&cam.name).to_owned();
        let root = format!("{cams}/{name}");
        if let Some(winners) = &enc.winners {
            let (w, h) = (cam.width(), cam.height());
            let mask = slotscope_core::slots::upsample_patch_winners(winners, enc.grid, w, h);
            self.rec.log(
                format!("{root}/slots"),
                &SegmentationImage::new(
                    mask,
                    ImageFormat::segmentation([w, h], ChannelDatatype::U8),
                )
                .with_opacity(0.45),
            )?;
            self.log_binding(&format!("{slots}/{name}"), step, cam, winners, enc.grid)?;
        }
        if let (true, Some(soft)) = (self.soft_masks, &enc.soft_masks) {
            let (w, h) = (cam.width() as usize, cam.height() as usize);
            for (k, m) in soft.iter().enumerate() {
                // The slot's colour, its mask as alpha, each patch a block (nearest).
                let c = SLOT_COLORS[k % SLOT_COLORS.len()];
                let mut rgba = Vec::with_capacity(w * h * 4);
                for y in 0..h {
                    let row = y * enc.grid / h;
                    for x in 0..w {
                        let a = m[row * enc.grid + x * enc.grid / w].clamp(0.0, 1.0);
                        rgba.extend_from_slice(&[c[0], c[1], c[2], (a * 255.0).round() as u8]);
                    }
                }
                self.rec.log(
                    format!("{root}/slots/{k}"),
                    &rerun::Image::from_rgba32(rgba, [w as u32, h as u32]),
                )?;
            }
        }
        if let Some(counts) = &enc.patch_counts {
            self.rec.log(
                format!("{slots}/{name}/patch_counts"),
                &rerun::BarChart::new(counts.as_slice()),
            )?;
        }
        if let Some(norm) = &enc.token_norm {
            let t = rerun::Tensor::new(rerun::datatypes::TensorData::new(
                vec![enc.grid as u64, enc.grid as u64],
                rerun::datatypes::TensorBuffer::F32(norm.clone().into()),
            ));
            self.rec.log(format!("{root}/token_norm"), &t)?;
        }
        if let Some(att) = &enc.cls_attention {
            // Mean over heads on the patch grid, as a heat map.
            let t = rerun::Tensor::new(rerun::datatypes::TensorData::new(
                vec![enc.grid as u64, enc.grid as u64],
                rerun::datatypes::TensorBuffer::F32(att.clone().into()),
            ));
            self.rec.log(format!("{root}/cls_attention"), &t)?;
        }
        Ok(())
    }

    /// Slot ↔ object IoU on the patch grid: a table, a series per object, and the
    /// binding-loss event when the cube's slot gives way under occlusion.
    fn log_binding(
        &mut self,
        root: &str,
        step: u32,
        cam: &CameraFrame,
        winners: &[u32],
        grid: usize,
    ) -> Result<()> {
        let name = camera_entity(&cam.name).to_owned();
        let labels = pool_segmentation(
            &cam.segmentation,
            cam.width(),
            cam.height(),
            grid,
            &self.segmentation,
        );
        let table = BindingTable::new(winners, &labels, SLOT_COLORS.len());
        let mut md = format!(
            "**{name} camera, step {step}** — slot → object by IoU on the {grid}×{grid} patch grid\n\n\
             | slot | patches | binds to | IoU |\n|---|---|---|---|\n"
        );
        for k in 0..SLOT_COLORS.len() {
            let patches = winners.iter().filter(|&&w| w as usize == k).count();
            let (obj, iou) = table
                .bound_object(k)
                .map_or(("—".to_owned(), 0.0), |(o, i)| (o.name().to_owned(), i));
            md += &format!("| slot {k} | {patches} | {obj} | {iou:.2} |\n");
        }
        md += "\n| object | patches | best slot | IoU |\n|---|---|---|---|\n";
        for (o, class) in OBJECTS.iter().enumerate() {
            let best = table
                .best_slot(*class)
                .map_or("not in view".to_owned(), |(k, i)| {
                    format!("slot {k} | {i:.2}")
                });
            md += &format!(
                "| {} | {} | {best} |\n",
                class.name(),
                table.object_patches[o]
            );
            self.rec.log(
                format!("{root}/binding/{}", class.name()),
                &Scalars::new(table.iou.iter().map(|row| row[o])),
            )?;
        }
        self.rec.log(
            format!("{root}/binding"),
            &rerun::TextDocument::from_markdown(md),
        )?;
        let cube_ids = self.segmentation.ids_of(ObjectClass::Cube);
        let cube_pixels =
            mask_stats(&cam.segmentation, cam.width(), &cube_ids).map_or(0, |m| m.pixels);
        let best = table.best_slot(ObjectClass::Cube);
        if self
            .binding
            .entry(root.to_owned())
            .or_default()
            .update(cube_pixels, best.map(|b| b.1))
        {
            self.event(
                step,
                format!(
                    "binding lost ({root}): the cube's best slot IoU is {:.2} (< {BINDING_LOSS_IOU}) while it is {} px, under {:.0} % of its most visible",
                    best.map_or(0.0, |b| b.1),
                    cube_pixels,
                    100.0 * slotscope_core::binding::OCCLUDED_SHARE
                ),
            )?;
        }
        Ok(())
    }

    fn log_camera(&self, cam: &CameraFrame, goal: [f32; 3], first: bool) -> Result<()> {
        let rec = &self.rec;
        let root = format!("world/cameras/{}", camera_entity(&cam.name));
        let c = &cam.camera;
        if first {
            // Cameras are fixed for the episode: log the pose once, at step 0.
            let pose = c.camera_to_world();
            let ([fx, fy], [cx, cy]) = c.focal_and_principal();
            rec.log(
                root.as_str(),
                &[
                    &Transform3D::from_translation_rotation(
                        pose.translation.map(|v| v as f32),
                        Quaternion::from_wxyz(pose.quaternion_wxyz().map(|v| v as f32)),
                    ) as &dyn rerun::AsComponents,
                    &Pinhole::from_focal_length_and_resolution(
                        [fx as f32, fy as f32],
                        [c.width as f32, c.height as f32],
                    )
                    .with_principal_point([cx as f32, cy as f32]),
                ],
            )?;
        }
        if !cam.is_rendered() {
            return Ok(()); // an eval step no window needed: pose only
        }
        rec.log(
            format!("{root}/rgb"),
            &EncodedImage::from_file_contents(jpeg(cam)?).with_media_type(MediaType::JPEG),
        )?;
        // One byte per pixel whenever every id fits (they do in both tasks: < 40 ids), half
        // the file size of u16; u16 otherwise.
        let (seg_bytes, dtype) = if cam.segmentation.iter().all(|&v| v <= u8::MAX as u16) {
            let b: Vec<u8> = cam.segmentation.iter().map(|&v| v as u8).collect();
            (b, ChannelDatatype::U8)
        } else {
            let b: Vec<u8> = cam
                .segmentation
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect();
            (b, ChannelDatatype::U16)
        };
        rec.log(
            format!("{root}/segmentation"),
            &SegmentationImage::new(
                seg_bytes,
                ImageFormat::segmentation([c.width, c.height], dtype),
            )
            .with_opacity(0.5),
        )?;
        let goal = goal.map(f64::from);
        match c.project(goal) {
            Some(p) => rec.log(
                format!("{root}/goal"),
                &Points2D::new([[p.pixel[0] as f32, p.pixel[1] as f32]])
                    .with_radii([3.0])
                    .with_colors([class_color(ObjectClass::Goal)])
                    .with_labels(["goal (projected)"]),
            )?,
            None => rec.log(format!("{root}/goal"), &rerun::Clear::flat())?,
        }
        if let Some(approx) = self.calibration.as_ref().and_then(|c| c.get(&cam.name)) {
            match approx.apply(c).project(goal) {
                Some(p) => rec.log(
                    format!("{root}/goal_approx"),
                    &Points2D::new([[p.pixel[0] as f32, p.pixel[1] as f32]])
                        .with_radii([3.0])
                        .with_colors([Rgba32::from_rgb(0xff, 0xa5, 0x00)])
                        .with_labels(["goal (approx. calibration)"]),
                )?,
                None => rec.log(format!("{root}/goal_approx"), &rerun::Clear::flat())?,
            }
        }
        // Where the marker really is: the centroid of the goal's pixels, and the error of the
        // exact projection against it.
        let goal_ids = self.segmentation.ids_of(ObjectClass::Goal);
        let marker = mask_stats(&cam.segmentation, c.width, &goal_ids);
        match (marker, c.project(goal)) {
            (Some(m), Some(p)) => {
                rec.log(
                    format!("{root}/goal_marker"),
                    &Points2D::new([[m.centroid[0] as f32, m.centroid[1] as f32]])
                        .with_radii([2.0])
                        .with_colors([Rgba32::WHITE])
                        .with_labels(["goal marker (segmentation centroid)"]),
                )?;
                let err = ((m.centroid[0] - p.pixel[0]).powi(2)
                    + (m.centroid[1] - p.pixel[1]).powi(2))
                .sqrt();
                rec.log(
                    format!("episode/goal_error_px/{}", camera_entity(&cam.name)),
                    &Scalars::single(err),
                )?;
            }
            _ => rec.log(format!("{root}/goal_marker"), &rerun::Clear::flat())?,
        }
        Ok(())
    }

    /// Logs the outcome (and, for a failure, its taxonomy label at the deciding step) and
    /// closes the recording (its data is then in the file's queue).
    /// `evidence` (any episode's classification) places the first-grasp, closest-approach
    /// and drop events; `taxonomy` (failed episodes only) the label.
    pub fn end(
        self,
        step: u32,
        outcome: &Outcome,
        evidence: Option<&Classification>,
        taxonomy: Option<&Classification>,
    ) -> Result<()> {
        if let Some(c) = evidence {
            if let Some(g) = c.first_grasp_step {
                self.event(g as u32, format!("first grasp at step {g}"))?;
            }
            self.event(
                c.closest_step as u32,
                format!(
                    "closest approach: TCP {:.3} m from the goal at step {}",
                    c.min_tcp_to_goal, c.closest_step
                ),
            )?;
            if c.label == slotscope_core::taxonomy::Label::Drop {
                if let Some(d) = c.deciding_step {
                    self.event(d as u32, format!("drop: released at step {d}"))?;
                }
            }
        }
        if let Some(c) = taxonomy {
            self.rec
                .set_time_sequence("step", c.deciding_step.unwrap_or(0) as i64);
            self.rec.log(
                "episode/taxonomy",
                &TextLog::new(format!("{}: {}", c.label, c.describe()))
                    .with_level(TextLogLevel::WARN),
            )?;
        }
        self.rec.set_time_sequence("step", step as i64);
        let level = match outcome {
            Outcome::Success { .. } => TextLogLevel::INFO,
            Outcome::Failure { .. } => TextLogLevel::WARN,
            Outcome::Interrupted { .. } => TextLogLevel::ERROR,
        };
        self.rec.log(
            "episode/outcome",
            &TextLog::new(outcome.text()).with_level(level),
        )?;
        self.rec.flush_blocking()?;
        Ok(())
    }
}

fn jpeg(cam: &CameraFrame) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(cam.rgb.len() / 8);
    JpegEncoder::new_with_quality(&mut out, JPEG_QUALITY).encode(
        &cam.rgb,
        cam.width(),
        cam.height(),
        image::ExtendedColorType::Rgb8,
    )?;
    Ok(out)
}

fn class_color(c: ObjectClass) -> Rgba32 {
    let [r, g, b, a] = c.color();
    Rgba32::from_unmultiplied_rgba(r, g, b, a)
}
