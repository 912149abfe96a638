//! Drawing the app: the run panel, both camera views with their overlays, patch counts and
//! binding per camera, the scrubber with its plots and event markers, the episode list.

use super::state::{AppState, CameraView, Command, Layer, Opacity, PolicyChoice, StepView};
use super::worker::Worker;
use crate::sim::EnvId;
use egui::{Color32, ColorImage, RichText, TextureHandle, TextureOptions};
use egui_plot::{Bar, BarChart, Line, Plot, PlotPoints, VLine};
use slotscope_core::encoders::EncoderKind;
use slotscope_core::taxonomy::Label;
use std::collections::HashMap;
use std::sync::atomic::Ordering;

use slotscope_core::slots::SLOT_COLORS;

pub struct GuiApp {
    pub state: AppState,
    worker: Option<Worker>,
    /// Camera textures, keyed by what they show (episode, step, camera, layers).
    textures: HashMap<String, (String, TextureHandle)>,
    /// Screen pixels per image pixel of the camera views ([`view_scale`]).
    view_scale: f32,
}

impl GuiApp {
    /// `worker: None` draws the state alone (tests of the drawing).
    pub fn new(worker: Option<Worker>) -> GuiApp {
        GuiApp {
            state: AppState::new(),
            view_scale: 1.5,
            worker,
            textures: HashMap::new(),
        }
    }

    pub fn worker(&self) -> Option<&Worker> {
        self.worker.as_ref()
    }

    fn send(&mut self, c: Command) {
        match &self.worker {
            Some(w) => {
                if matches!(c, Command::Run(_)) {
                    self.state.running = true;
                    self.state.error = None;
                }
                w.send(c)
            }
            None => self.state.error = Some("no worker thread".into()),
        }
    }

    /// One frame: take the worker's news, then draw everything.
    pub fn ui(&mut self, ui: &mut egui::Ui) {
        if let Some(w) = &self.worker {
            for ev in w.poll() {
                self.state.apply(ev);
            }
        }
        if let Some(err) = self.state.error.clone() {
            egui::Panel::top("error").show(ui, |ui| {
                ui.horizontal(|ui| {
                    ui.label(RichText::new(format!("error: {err}")).color(Color32::LIGHT_RED));
                    if ui.button("dismiss").clicked() {
                        self.state.error = None;
                    }
                });
            });
        }
        egui::Panel::left("run")
            .resizable(true)
            .default_size(250.0)
            .show(ui, |ui| self.run_panel(ui));
        egui::Panel::right("episodes")
            .resizable(true)
            .default_size(260.0)
            .show(ui, |ui| self.episode_list(ui));
        egui::Panel::bottom("timeline")
            .resizable(true)
            .default_size(230.0)
            .show(ui, |ui| self.timeline(ui));
        egui::CentralPanel::default().show(ui, |ui| self.cameras(ui));
        if self.state.running {
            ui.ctx()
                .request_repaint_after(std::time::Duration::from_millis(50));
        }
    }

    fn run_panel(&mut self, ui: &mut egui::Ui) {
        ui.heading("Run settings");
        let s = &mut self.state.settings;
        egui::ComboBox::from_label("env")
            .selected_text(s.env.as_str())
            .show_ui(ui, |ui| {
                for e in [EnvId::PickCube, EnvId::StackCube] {
                    ui.selectable_value(&mut s.env, e, e.as_str());
                }
            });
        let mut expert = s.policy == PolicyChoice::Expert;
        ui.horizontal(|ui| {
            ui.radio_value(&mut expert, true, "expert");
            ui.radio_value(&mut expert, false, "checkpoint");
        });
        match (&mut s.policy, expert) {
            (PolicyChoice::Expert, false) => s.policy = PolicyChoice::Checkpoint(String::new()),
            (PolicyChoice::Checkpoint(_), true) => s.policy = PolicyChoice::Expert,
            _ => {}
        }
        if let PolicyChoice::Checkpoint(dir) = &mut s.policy {
            ui.add(egui::TextEdit::singleline(dir).hint_text("runs/NAME/ckpt_0200"));
            ui.horizontal(|ui| {
                ui.label("re-plan every");
                ui.add(egui::DragValue::new(&mut s.replan_every).range(1..=10));
            });
            ui.checkbox(&mut s.counterfactual, "expert counterfactual")
                .on_hover_text("At each prediction, ask the motion planner what it would do from this state (slower; the episode is unchanged)");
            use slotscope_core::policy::GoalMode;
            egui::ComboBox::from_label("goal")
                .selected_text(
                    s.goal
                        .map_or("the checkpoint's".to_owned(), |g| g.to_string()),
                )
                .show_ui(ui, |ui| {
                    ui.selectable_value(&mut s.goal, None, "the checkpoint's");
                    for g in [
                        GoalMode::None,
                        GoalMode::TwoDApprox,
                        GoalMode::TwoDExact,
                        GoalMode::ThreeDOracle,
                    ] {
                        ui.selectable_value(&mut s.goal, Some(g), g.to_string());
                    }
                });
        }
        egui::ComboBox::from_label("encoder")
            .selected_text(s.encoder.map_or("none", |k| k.id()))
            .show_ui(ui, |ui| {
                ui.selectable_value(&mut s.encoder, None, "none");
                for k in EncoderKind::ALL {
                    ui.selectable_value(&mut s.encoder, Some(k), k.id());
                }
            });
        ui.add(egui::TextEdit::singleline(&mut s.weights).hint_text("weights (checkpoint.pt.tar)"));
        egui::Grid::new("numbers").show(ui, |ui| {
            ui.label("seed");
            ui.add(egui::DragValue::new(&mut s.seed));
            ui.end_row();
            ui.label("episodes");
            ui.add(egui::DragValue::new(&mut s.episodes).range(1..=1000));
            ui.end_row();
            ui.label("max steps");
            ui.add(egui::DragValue::new(&mut s.max_steps).range(1..=2000));
            ui.end_row();
        });
        ui.separator();
        let running = self.state.running;
        ui.horizontal_wrapped(|ui| {
            if ui.add_enabled(!running, egui::Button::new("Run")).clicked() {
                let settings = self.state.settings.clone();
                self.send(Command::Run(settings));
            }
            let paused = self.state.paused;
            if ui
                .add_enabled(
                    running,
                    egui::Button::new(if paused { "Resume" } else { "Pause" }),
                )
                .clicked()
            {
                self.state.paused = !paused;
                if let Some(w) = &self.worker {
                    w.control.paused.store(!paused, Ordering::SeqCst);
                }
            }
            if ui
                .add_enabled(running && self.state.paused, egui::Button::new("Step"))
                .clicked()
            {
                if let Some(w) = &self.worker {
                    w.control.step_tokens.fetch_add(1, Ordering::SeqCst);
                }
            }
            if ui.add_enabled(running, egui::Button::new("Stop")).clicked() {
                if let Some(w) = &self.worker {
                    w.control.stop.store(true, Ordering::SeqCst);
                    w.control.paused.store(false, Ordering::SeqCst);
                }
            }
            if ui
                .add_enabled(!running, egui::Button::new("Reset"))
                .clicked()
            {
                self.state.episodes.clear();
                self.state.selected = None;
                self.state.scrub = 0;
                self.textures.clear();
            }
        });
        ui.separator();
        ui.heading("Recording");
        match self.state.recording.clone() {
            Some(rrd) => {
                ui.label(rrd.display().to_string());
                if ui.button("Open in Rerun").clicked() {
                    let exe = crate::sim::python::rerun_exe();
                    if let Err(e) = std::process::Command::new(&exe).arg(&rrd).spawn() {
                        self.state.error = Some(format!(
                            "cannot start {} ({e}): run `bash scripts/setup.sh`, which installs rerun-sdk",
                            exe.display()
                        ));
                    }
                }
                ui.horizontal(|ui| {
                    ui.add(
                        egui::TextEdit::singleline(&mut self.state.save_path).desired_width(150.0),
                    );
                    if ui.button("Save .rrd").clicked() {
                        let to = std::path::PathBuf::from(&self.state.save_path);
                        let r = to
                            .parent()
                            .filter(|d| !d.as_os_str().is_empty())
                            .map_or(Ok(()), std::fs::create_dir_all)
                            .and_then(|()| std::fs::copy(&rrd, &to).map(|_| ()));
                        if let Err(e) = r {
                            self.state.error = Some(format!("cannot save {}: {e}", to.display()));
                        }
                    }
                });
            }
            None => {
                ui.label("(after the first run)");
            }
        }
    }

    fn episode_list(&mut self, ui: &mut egui::Ui) {
        ui.heading("Episodes");
        egui::ComboBox::from_label("label")
            .selected_text(self.state.label_filter.map_or("all", |l| l.name()))
            .show_ui(ui, |ui| {
                ui.selectable_value(&mut self.state.label_filter, None, "all");
                for l in Label::ALL {
                    ui.selectable_value(&mut self.state.label_filter, Some(l), l.name());
                }
            });
        let mut chosen = None;
        egui::ScrollArea::vertical().show(ui, |ui| {
            for i in self.state.visible() {
                let e = &self.state.episodes[i];
                let text = format!(
                    "seed {} · {} steps · {}",
                    e.seed,
                    e.length,
                    match (&e.label, &e.outcome) {
                        (Some(l), _) => l.name().to_owned(),
                        (None, Some(o)) => o.clone(),
                        (None, None) => "running".into(),
                    }
                );
                if ui
                    .selectable_label(self.state.selected == Some(i), text)
                    .clicked()
                {
                    chosen = Some(i);
                }
            }
        });
        if let Some(i) = chosen {
            if let Some(cmd) = self.state.select(i) {
                self.send(cmd);
            }
        }
    }

    fn timeline(&mut self, ui: &mut egui::Ui) {
        let max = self.state.scrub_max();
        ui.horizontal(|ui| {
            ui.label("step");
            let r = ui.add(egui::Slider::new(&mut self.state.scrub, 0..=max.max(1)));
            if r.changed() {
                self.state.follow = false;
            }
        });
        let Some(e) = self.state.selected.and_then(|i| self.state.episodes.get(i)) else {
            return;
        };
        let tcp: PlotPoints = e
            .steps
            .iter()
            .map(|s| [s.step as f64, s.tcp_to_goal])
            .collect();
        let grasp: PlotPoints = e
            .steps
            .iter()
            .map(|s| [s.step as f64, if s.is_grasped { 0.3 } else { 0.0 }])
            .collect();
        let var: PlotPoints = e
            .action_variance(5)
            .into_iter()
            .map(|(t, v)| [t as f64, (v * 100.0).min(1.0)])
            .collect();
        let divergence: Vec<[f64; 2]> = e
            .steps
            .iter()
            .filter_map(|s| s.divergence.map(|d| [s.step as f64, d]))
            .collect();
        let scrub = self.state.scrub as f64;
        let events = e.events.clone();
        Plot::new("signals")
            .legend(egui_plot::Legend::default())
            .allow_scroll(false)
            .show(ui, |p| {
                p.line(Line::new("TCP-goal distance (m)", tcp));
                p.line(Line::new("grasped (0.3)", grasp));
                p.line(Line::new("action variance ×100", var));
                if !divergence.is_empty() {
                    p.line(
                        Line::new(
                            "divergence from the expert (rad)",
                            PlotPoints::from(divergence),
                        )
                        .color(EXPERT_COLOR),
                    );
                }
                p.vline(VLine::new("step", scrub).color(Color32::WHITE));
                for (t, text) in &events {
                    p.vline(VLine::new(text.clone(), *t as f64).color(Color32::YELLOW));
                }
            });
    }

    fn cameras(&mut self, ui: &mut egui::Ui) {
        let t = &mut self.state.toggles;
        ui.horizontal(|ui| {
            ui.checkbox(&mut t.slots, "slot masks");
            ui.checkbox(&mut t.heat, "token norm / attention");
            ui.checkbox(&mut t.attention, "policy attention");
            ui.checkbox(&mut t.segmentation, "segmentation");
            ui.checkbox(&mut t.goal, "goal projection");
            ui.checkbox(&mut t.marker, "marker centroid");
            ui.checkbox(&mut t.paths, "TCP paths")
                .on_hover_text("blue: where the chunk's joint targets send the TCP; green: the expert's path from the same state");
        });
        ui.collapsing("overlay opacity", |ui| {
            let o = &mut self.state.toggles.opacity;
            for (v, name) in [
                (&mut o.slots, "slots"),
                (&mut o.heat, "heat"),
                (&mut o.attention, "attention"),
                (&mut o.segmentation, "segmentation"),
            ] {
                ui.add(egui::Slider::new(v, 0.0..=1.0).text(format!("{name} opacity")));
            }
        });
        let Some(step) = self.state.current().cloned() else {
            ui.label("Press Run, or pick an episode.");
            return;
        };
        let key = format!("{:?}-{}", self.state.selected, step.step);
        self.view_scale = view_scale(
            ui.available_size(),
            &step.cameras,
            ui.spacing().item_spacing.x,
        );
        ui.horizontal_top(|ui| {
            for cam in &step.cameras {
                ui.vertical(|ui| self.camera(ui, &key, &step, cam));
            }
        });
    }

    fn camera(&mut self, ui: &mut egui::Ui, key: &str, step: &StepView, cam: &CameraView) {
        let layers = self.state.layers(cam);
        ui.label(format!("{} · step {}", cam.name, step.step));
        let opacity = self.state.toggles.opacity;
        let id = format!("{key}-{}-{layers:?}-{opacity:?}", cam.name);
        let tex = match self.textures.get(&cam.name) {
            Some((k, t)) if *k == id => t.clone(),
            _ => {
                let t = ui.ctx().load_texture(
                    &cam.name,
                    compose_with(cam, &layers, &opacity),
                    TextureOptions::NEAREST,
                );
                self.textures.insert(cam.name.clone(), (id, t.clone()));
                t
            }
        };
        let scale = self.view_scale;
        let size = egui::vec2(cam.width as f32, cam.height as f32) * scale;
        let r = ui.add(egui::Image::new((tex.id(), size)).sense(egui::Sense::hover()));
        let to_screen = |p: [f32; 2]| r.rect.min + egui::vec2(p[0], p[1]) * scale;
        if layers.contains(&Layer::GoalProjection) {
            if let Some(g) = cam.goal_px {
                ui.painter()
                    .circle_stroke(to_screen(g), 6.0, (2.0, Color32::GREEN));
            }
        }
        if layers.contains(&Layer::Paths) {
            for (px, color) in [(&cam.chunk_px, CHUNK_COLOR), (&cam.expert_px, EXPERT_COLOR)] {
                if px.len() >= 2 {
                    let pts: Vec<egui::Pos2> = px.iter().map(|&p| to_screen(p)).collect();
                    ui.painter().add(egui::Shape::line(pts, (2.0, color)));
                }
            }
        }
        if layers.contains(&Layer::MarkerCentroid) {
            if let Some(m) = cam.marker_px {
                ui.painter()
                    .circle_filled(to_screen(m), 2.5, Color32::WHITE);
            }
        }
        if let Some(pos) = r.hover_pos() {
            let p = (pos - r.rect.min) / scale;
            if let Some((row, col, slot, class)) = cam.patch_at(p.x, p.y) {
                r.on_hover_text(format!(
                    "patch ({row}, {col}): {}, object {}",
                    slot.map_or("no slots".into(), |s| format!("slot {s}")),
                    class.name()
                ));
            }
        }
        if let Some(counts) = &cam.patch_counts {
            let bars: Vec<Bar> = counts
                .iter()
                .enumerate()
                .map(|(k, &c)| {
                    let [r, g, b] = SLOT_COLORS[k % SLOT_COLORS.len()];
                    Bar::new(k as f64, c as f64).fill(Color32::from_rgb(r, g, b))
                })
                .collect();
            Plot::new(format!("counts-{}", cam.name))
                .height(90.0)
                .x_axis_formatter(slot_axis)
                .width(size.x)
                .allow_drag(false)
                .allow_scroll(false)
                .show(ui, |p| p.bar_chart(BarChart::new("patches per slot", bars)));
        }
        if let Some(att) = &cam.attention {
            let bars: Vec<Bar> = att
                .iter()
                .enumerate()
                .map(|(k, &a)| {
                    let [r, g, b] = SLOT_COLORS[k % SLOT_COLORS.len()];
                    Bar::new(k as f64, a as f64)
                        .fill(Color32::from_rgb(r, g, b))
                        .name(format!("slot {k}"))
                })
                .collect();
            Plot::new(format!("attention-{}", cam.name))
                .height(90.0)
                .x_axis_formatter(slot_axis)
                .width(size.x)
                .allow_drag(false)
                .allow_scroll(false)
                .show(ui, |p| {
                    p.bar_chart(BarChart::new("policy attention per token", bars))
                });
        }
        if let Some(b) = &cam.binding {
            egui::Grid::new(format!("binding-{}", cam.name))
                .striped(true)
                .show(ui, |ui| {
                    ui.strong("slot");
                    ui.strong("binds to");
                    ui.strong("IoU");
                    ui.end_row();
                    for k in 0..b.iou.len() {
                        ui.label(format!("slot {k}"));
                        match b.bound_object(k) {
                            Some((o, iou)) => {
                                ui.label(o.name());
                                ui.label(format!("{iou:.2}"));
                            }
                            None => {
                                ui.label("—");
                                ui.label("");
                            }
                        }
                        ui.end_row();
                    }
                });
        }
    }
}

/// The chunk's TCP path and the expert's (as in the recordings).
const CHUNK_COLOR: Color32 = Color32::from_rgb(60, 170, 255);
const EXPERT_COLOR: Color32 = Color32::from_rgb(40, 200, 80);

/// The bar charts' x axis: slot indices at whole numbers, nothing between.
fn slot_axis(mark: egui_plot::GridMark, _range: &std::ops::RangeInclusive<f64>) -> String {
    let v = mark.value;
    if v >= 0.0 && (v - v.round()).abs() < 1e-6 {
        format!("slot {}", v.round() as usize)
    } else {
        String::new()
    }
}

/// The cameras' on-screen scale: as large as the panel allows (side by side, about 60 % of
/// its height for the images, the rest for the bars and tables), in steps of 1/16 so that each
/// 16-pixel patch covers a whole number of screen pixels (the overlays stay on the patch grid).
pub fn view_scale(avail: egui::Vec2, cams: &[CameraView], gap: f32) -> f32 {
    let n = cams.len().max(1) as f32;
    let (w, h) = cams
        .first()
        .map_or((224.0, 224.0), |c| (c.width as f32, c.height as f32));
    let fit = ((avail.x - gap * n) / n / w).min(avail.y * 0.6 / h);
    ((fit * 16.0).floor() / 16.0).clamp(0.5, 6.0)
}

/// The camera image with its raster overlays blended in at the default opacities.
pub fn compose(cam: &CameraView, layers: &[Layer]) -> ColorImage {
    compose_with(cam, layers, &Opacity::default())
}

/// [`compose`] at the sliders' opacities.
pub fn compose_with(cam: &CameraView, layers: &[Layer], o: &Opacity) -> ColorImage {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut px: Vec<Color32> = cam
        .rgb
        .chunks_exact(3)
        .map(|c| Color32::from_rgb(c[0], c[1], c[2]))
        .collect();
    let blend = |p: &mut Color32, c: [u8; 3], a: f32| {
        let mix = |x: u8, y: u8| (x as f32 * (1.0 - a) + y as f32 * a) as u8;
        *p = Color32::from_rgb(mix(p.r(), c[0]), mix(p.g(), c[1]), mix(p.b(), c[2]));
    };
    if layers.contains(&Layer::Segmentation) {
        for (p, class) in px.iter_mut().zip(&cam.classes) {
            let [r, g, b, a] = class.color();
            if a > 0 {
                blend(p, [r, g, b], o.segmentation);
            }
        }
    }
    if let (true, Some(winners)) = (layers.contains(&Layer::Slots), &cam.winners) {
        for y in 0..h {
            for x in 0..w {
                let g = slotscope_core::encoders::PATCH_GRID;
                let k = winners[(y * g / h) * g + x * g / w] as usize;
                blend(
                    &mut px[y * w + x],
                    SLOT_COLORS[k % SLOT_COLORS.len()],
                    o.slots,
                );
            }
        }
    }
    if let (true, Some(heat)) = (layers.contains(&Layer::Heat), &cam.heat) {
        // Normalised to the frame's range, painted red with its value as the weight.
        let (lo, hi) = heat
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        let span = (hi - lo).max(1e-12);
        let g = slotscope_core::encoders::PATCH_GRID;
        for y in 0..h {
            for x in 0..w {
                let v = (heat[(y * g / h) * g + x * g / w] - lo) / span;
                blend(&mut px[y * w + x], [230, 40, 20], o.heat * v);
            }
        }
    }
    if let (true, Some(att)) = (layers.contains(&Layer::Attention), &cam.attention) {
        // Each patch takes its token's weight (its winning slot, or its pooled cell),
        // normalised to the camera's largest, painted blue.
        let g = slotscope_core::encoders::PATCH_GRID;
        let top = att.iter().copied().fold(1e-12, f32::max);
        let side = (att.len() as f64).sqrt().round() as usize;
        for y in 0..h {
            for x in 0..w {
                let p = (y * g / h) * g + x * g / w;
                let token = match &cam.winners {
                    Some(wn) => wn[p] as usize,
                    None if side * side == att.len() => {
                        (p / g) * side / g * side + (p % g) * side / g
                    }
                    None => continue,
                };
                blend(
                    &mut px[y * w + x],
                    [30, 90, 255],
                    o.attention * att[token] / top,
                );
            }
        }
    }
    ColorImage::new([w, h], px)
}

impl eframe::App for GuiApp {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        GuiApp::ui(self, ui);
    }
}
