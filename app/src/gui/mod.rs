//! `slotscope gui`: the desktop debugger (eframe/egui). State apart from drawing
//! ([`state`]), the simulator and models on a worker thread ([`worker`]), drawing ([`app`]).

pub mod app;
pub mod state;
pub mod worker;

use crate::args::EncoderArg;
use crate::sim::EnvId;
use anyhow::Result;
use app::GuiApp;
use clap::Args;
use state::{Command, PolicyChoice};
use std::path::PathBuf;
use worker::Worker;

#[derive(Args, Debug, Clone)]
pub struct GuiArgs {
    #[arg(long, value_enum, default_value = "PickCube-v1")]
    pub env: EnvId,
    /// A checkpoint folder (default: the bundled PickCube-v1 policy on PickCube-v1, else the expert).
    #[arg(long)]
    pub policy: Option<PathBuf>,
    #[arg(long, value_enum)]
    pub encoder: Option<EncoderArg>,
    #[arg(long)]
    pub weights: Option<PathBuf>,
    #[arg(long, default_value_t = 10000)]
    pub seed: u64,
    #[arg(long, default_value_t = 3)]
    pub episodes: u32,
    #[arg(long, default_value_t = 200)]
    pub max_steps: u32,
    /// Start the run at once.
    #[arg(long)]
    pub autorun: bool,
    /// Start the run, save a PNG of the window when the first episode ends, and quit.
    #[arg(long)]
    pub screenshot: Option<PathBuf>,
}

/// `--autorun` / `--screenshot`: start a run at once; save the window once an episode has
/// finished, then close (how the README's screenshot is made under Xvfb).
struct Scripted {
    app: GuiApp,
    started: bool,
    shot: Option<std::path::PathBuf>,
    requested: bool,
}

impl eframe::App for Scripted {
    fn ui(&mut self, ui: &mut egui::Ui, _frame: &mut eframe::Frame) {
        if !self.started {
            self.started = true;
            if let Some(w) = self.app_worker() {
                w.send(Command::Run(self.app.state.settings.clone()));
                self.app.state.running = true;
            }
        }
        self.app.ui(ui);
        let ctx = ui.ctx().clone();
        if let Some(path) = self.shot.clone() {
            let done = self.app.state.episodes.iter().any(|e| e.outcome.is_some());
            if done && !self.requested {
                // Show the last frame of the finished episode, then take the picture.
                self.app.state.scrub = self.app.state.scrub_max();
                self.requested = true;
                ctx.send_viewport_cmd(egui::ViewportCommand::Screenshot(Default::default()));
            }
            let shots: Vec<std::sync::Arc<egui::ColorImage>> = ctx.input(|i| {
                i.raw
                    .events
                    .iter()
                    .filter_map(|e| match e {
                        egui::Event::Screenshot { image, .. } => Some(image.clone()),
                        _ => None,
                    })
                    .collect()
            });
            if let Some(img) = shots.first() {
                let rgba: Vec<u8> = img.pixels.iter().flat_map(|p| p.to_array()).collect();
                let [w, h] = img.size;
                match image::RgbaImage::from_raw(w as u32, h as u32, rgba).map(|i| i.save(&path)) {
                    Some(Ok(())) => eprintln!("screenshot: {}", path.display()),
                    _ => eprintln!("error: cannot write the screenshot {}", path.display()),
                }
                ctx.send_viewport_cmd(egui::ViewportCommand::Close);
            }
            ctx.request_repaint_after(std::time::Duration::from_millis(100));
        }
    }
}

impl Scripted {
    fn app_worker(&self) -> Option<&Worker> {
        self.app.worker()
    }
}

pub fn run(args: &GuiArgs) -> Result<()> {
    let args = args.clone();
    let options = eframe::NativeOptions {
        viewport: egui::ViewportBuilder::default()
            .with_title("slotscope")
            .with_inner_size([1500.0, 900.0]),
        ..Default::default()
    };
    eframe::run_native(
        "slotscope",
        options,
        Box::new(move |cc| {
            let ctx = cc.egui_ctx.clone();
            let worker = Worker::spawn("recordings/gui".into(), move || ctx.request_repaint());
            let mut app = GuiApp::new(Some(worker));
            let s = &mut app.state.settings;
            s.env = args.env;
            s.seed = args.seed;
            s.episodes = args.episodes;
            s.max_steps = args.max_steps;
            s.encoder = args.encoder.map(Into::into);
            s.weights = args
                .weights
                .as_ref()
                .map(|p| crate::assets::shown(p))
                .unwrap_or_default();
            // Nothing given: the bundled models (the policy where it was trained).
            if s.encoder.is_none() && args.weights.is_none() {
                s.encoder = Some(slotscope_core::encoders::EncoderKind::SpotSmall);
                s.weights = crate::assets::shown(&crate::assets::encoder_weights());
            }
            match &args.policy {
                Some(p) => s.policy = PolicyChoice::Checkpoint(crate::assets::shown(p)),
                None if args.env == crate::sim::EnvId::PickCube
                    && crate::assets::policy_checkpoint().is_dir() =>
                {
                    s.policy = PolicyChoice::Checkpoint(crate::assets::shown(
                        &crate::assets::policy_checkpoint(),
                    ));
                }
                None => {}
            }
            if args.autorun || args.screenshot.is_some() {
                Ok(Box::new(Scripted {
                    app,
                    started: false,
                    shot: args.screenshot.clone(),
                    requested: false,
                }))
            } else {
                Ok(Box::new(app))
            }
        }),
    )
    .map_err(|e| {
        anyhow::anyhow!(
            "cannot open a window ({e}): slotscope gui needs a display (X11 or Wayland; headless: `xvfb-run scripts/slotscope gui`)"
        )
    })
}
