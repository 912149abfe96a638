//! What one episode logs: the layout in the README's "Recording layout" table.

use super::APP_ID;
use anyhow::Result;
use image::codecs::jpeg::JpegEncoder;
use rerun::{
    AnnotationContext, ChannelDatatype, EncodedImage, ImageFormat, MediaType, Pinhole, Points2D,
    Points3D, Quaternion, RecordingStream, RecordingStreamBuilder, Rgba32, Scalars,
    SegmentationImage, SeriesLines, TextLog, TextLogLevel, Transform3D, ViewCoordinates,
};
use slotscope_core::taxonomy::Classification;
use slotscope_core::{Action, CameraFrame, EpisodeInfo, ObjectClass, Observation};

/// JPEG quality for camera frames: small files, artefacts well below a patch (16 px).
const JPEG_QUALITY: u8 = 90;
/// SPOT's own palette (slot k = colour k).
const SLOT_COLORS: [[u8; 3]; 7] = [
    [0xe6, 0x19, 0x4b],
    [0x3c, 0xb4, 0x4b],
    [0xff, 0xe1, 0x19],
    [0x43, 0x63, 0xd8],
    [0xf5, 0x82, 0x31],
    [0x91, 0x1e, 0xb4],
    [0x46, 0xf0, 0xf0],
];
const JOINTS: [&str; 8] = ["j1", "j2", "j3", "j4", "j5", "j6", "j7", "gripper"];

/// Camera entity names: ManiSkill's `base_camera` → `base`, `side_camera` → `side`.
pub fn camera_entity(name: &str) -> &str {
    name.strip_suffix("_camera").unwrap_or(name)
}

/// What an encoder said about one camera image.
pub struct CameraEncoding {
    pub grid: usize,
    /// Per-patch winning slot (row-major), SPOT only.
    pub winners: Option<Vec<u32>>,
    /// Patches won per slot, SPOT only.
    pub patch_counts: Option<Vec<u32>>,
    /// CLS→patch attention averaged over heads, DINO only.
    pub cls_attention: Option<Vec<f32>>,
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
    rec: RecordingStream,
    tcp_trail: Vec<[f32; 3]>,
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
        let rec = RecordingStreamBuilder::new(APP_ID)
            .recording_id(format!("{}-seed{}-{run_id}", info.env_id, info.seed))
            .send_properties(true)
            .recording_name(format!(
                "{} seed {} ({})",
                info.env_id, info.seed, info.policy
            ))
            .set_sinks(vec![sink])?;
        // Reproducible files: no wall-clock timeline.
        rec.set_log_time_enabled(false);
        super::blueprint::send(&rec, info.with_slots)?;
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
        rec.log_static("policy/action", &SeriesLines::new().with_names(JOINTS))?;
        rec.log_static(
            "episode/info",
            &rerun::TextDocument::from_markdown(format!(
                "**{}**, seed {}, policy `{}` (episode {episode_index} of this file)",
                info.env_id, info.seed, info.policy
            )),
        )?;
        rec.set_time_sequence("episode", episode_index as i64);
        Ok(EpisodeLog {
            rec,
            tcp_trail: Vec::new(),
        })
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
    /// the patch counts, or the DINO CLS→patch attention.
    pub fn log_encoding(&self, step: u32, cam: &CameraFrame, enc: &CameraEncoding) -> Result<()> {
        let rec = &self.rec;
        rec.set_time_sequence("step", step as i64);
        let root = format!("world/cameras/{}", camera_entity(&cam.name));
        let name = camera_entity(&cam.name);
        if let Some(winners) = &enc.winners {
            let (w, h) = (cam.width(), cam.height());
            let mask = slotscope_core::slots::upsample_patch_winners(winners, enc.grid, w, h);
            rec.log(
                format!("{root}/slots"),
                &SegmentationImage::new(
                    mask,
                    ImageFormat::segmentation([w, h], ChannelDatatype::U8),
                )
                .with_opacity(0.45),
            )?;
        }
        if let Some(counts) = &enc.patch_counts {
            rec.log(
                format!("slots/{name}/patch_counts"),
                &rerun::BarChart::new(counts.as_slice()),
            )?;
        }
        if let Some(att) = &enc.cls_attention {
            // Mean over heads on the patch grid, as a heat map.
            let t = rerun::Tensor::new(rerun::datatypes::TensorData::new(
                vec![enc.grid as u64, enc.grid as u64],
                rerun::datatypes::TensorBuffer::F32(att.clone().into()),
            ));
            rec.log(format!("{root}/cls_attention"), &t)?;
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
        let mut jpeg = Vec::with_capacity(cam.rgb.len() / 8);
        JpegEncoder::new_with_quality(&mut jpeg, JPEG_QUALITY).encode(
            &cam.rgb,
            c.width,
            c.height,
            image::ExtendedColorType::Rgb8,
        )?;
        rec.log(
            format!("{root}/rgb"),
            &EncodedImage::from_file_contents(jpeg).with_media_type(MediaType::JPEG),
        )?;
        let seg_bytes: Vec<u8> = cam
            .segmentation
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        rec.log(
            format!("{root}/segmentation"),
            &SegmentationImage::new(
                seg_bytes,
                ImageFormat::segmentation([c.width, c.height], ChannelDatatype::U16),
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
        Ok(())
    }

    /// Logs the outcome (and, for a failure, its taxonomy label at the deciding step) and
    /// closes the recording (its data is then in the file's queue).
    pub fn end(
        self,
        step: u32,
        outcome: &Outcome,
        taxonomy: Option<&Classification>,
    ) -> Result<()> {
        if let Some(c) = taxonomy {
            self.rec
                .set_time_sequence("step", c.deciding_step.unwrap_or(0) as i64);
            self.rec.log(
                "episode/taxonomy",
                &TextLog::new(format!("{}: {}", c.label, crate::taxonomy::describe(c)))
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

fn class_color(c: ObjectClass) -> Rgba32 {
    let [r, g, b, a] = c.color();
    Rgba32::from_unmultiplied_rgba(r, g, b, a)
}
