//! The desktop app through egui_kittest, on the real app state and the real worker.
use egui_kittest::kittest::Queryable;
use slotscope::gui::app::GuiApp;
use slotscope::gui::state::{CameraView, EpisodeView, Layer, StepView};
use slotscope::gui::worker::Worker;

fn harness(app: GuiApp) -> egui_kittest::Harness<'static, GuiApp> {
    egui_kittest::Harness::builder()
        .with_size(egui::vec2(1500.0, 900.0))
        .build_ui_state(|ui, app: &mut GuiApp| app.ui(ui), app)
}

fn step(t: u32) -> StepView {
    StepView {
        step: t,
        cameras: vec![CameraView {
            name: "base_camera".into(),
            width: 224,
            height: 224,
            rgb: vec![90; 224 * 224 * 3],
            classes: vec![slotscope_core::ObjectClass::Table; 224 * 224],
            winners: Some(vec![2; 196]),
            patch_counts: Some(vec![0, 0, 196, 0, 0, 0, 0]),
            // A token-norm map rising left to right (a pooled tokenization's view).
            heat: Some((0..196).map(|p| (p % 14) as f32).collect()),
            attention: Some(vec![0.0, 0.0, 0.2, 0.0, 0.0, 0.0, 0.0]),
            binding: None,
            goal_px: Some([100.0, 90.0]),
            marker_px: Some([101.0, 90.0]),
            chunk_px: Vec::new(),
            expert_px: Vec::new(),
        }],
        tcp_to_goal: 0.2 - t as f64 * 0.01,
        is_grasped: t > 3,
        action: Some([t as f32 * 0.01; 8]),
        divergence: None,
    }
}

#[test]
fn pressing_run_with_the_expert_adds_an_episode() {
    let app = GuiApp::new(Some(Worker::spawn(super::scratch("gui"), || {})));
    let mut h = harness(app);
    h.state_mut().state.settings.episodes = 1;
    h.state_mut().state.settings.max_steps = 4;
    h.run_steps(2);
    h.get_by_label("Run").click();
    let t0 = std::time::Instant::now();
    while !h.state().state.episodes.iter().any(|e| e.outcome.is_some()) {
        assert!(
            t0.elapsed().as_secs() < 300,
            "no episode finished: {:?}",
            h.state().state.error
        );
        std::thread::sleep(std::time::Duration::from_millis(100));
        h.step();
    }
    // The run's Done (with its finished recording) follows the episode's outcome.
    while h.state().state.recording.is_none() {
        assert!(t0.elapsed().as_secs() < 300, "the run never finished");
        std::thread::sleep(std::time::Duration::from_millis(100));
        h.step();
    }
    h.run_steps(3);
    let s = &h.state().state;
    assert_eq!(s.episodes.len(), 1, "{:?}", s.error);
    let e = &s.episodes[0];
    assert_eq!((e.seed, e.length), (10000, 4));
    assert_eq!(
        e.steps.len(),
        5,
        "frames for steps 0..=4, loaded for scrubbing"
    );
    assert_eq!(e.steps[0].cameras.len(), 2, "both cameras");
    assert!(e.trajectory.is_some(), "recorded for replay");
    h.get_by_label_contains("seed 10000 · 4 steps");
    assert!(s.recording.as_ref().is_some_and(|p| p.is_file()));
}

#[test]
fn toggles_change_what_is_drawn_and_selecting_loads_the_scrubber() {
    let mut app = GuiApp::new(None);
    for (seed, n) in [(1u64, 3u32), (2, 7)] {
        app.state.episodes.push(EpisodeView {
            seed,
            steps: (0..=n).map(step).collect(),
            outcome: Some("failure".into()),
            label: Some(slotscope_core::taxonomy::Label::NoGrasp),
            length: n,
            ..Default::default()
        });
    }
    let mut h = harness(app);
    h.run_steps(2);
    h.get_by_label_contains("seed 2 · 7 steps").click();
    h.run_steps(2);
    assert_eq!(h.state().state.selected, Some(1));
    assert_eq!(
        h.state().state.scrub_max(),
        7,
        "the scrubber spans the selected episode"
    );
    let cam = h.state().state.current().unwrap().cameras[0].clone();
    let before = h.state().state.layers(&cam);
    assert!(before.contains(&Layer::Slots));
    let drawn = slotscope::gui::app::compose(&cam, &before);
    h.get_by_label("slot masks").click();
    h.get_by_label("segmentation").click();
    h.run_steps(2);
    let after = h.state().state.layers(&cam);
    assert!(
        !after.contains(&Layer::Slots) && after.contains(&Layer::Segmentation),
        "{after:?}"
    );
    assert_ne!(
        drawn.pixels,
        slotscope::gui::app::compose(&cam, &after).pixels,
        "the composed camera image changes"
    );
    // The heat map: on, the right edge is redder than the left; off, it is gone.
    assert!(after.contains(&Layer::Heat), "{after:?}");
    let heat = slotscope::gui::app::compose(&cam, &[Layer::Rgb, Layer::Heat]);
    let (left, right) = (heat.pixels[112 * 224 + 2], heat.pixels[112 * 224 + 221]);
    assert!(
        right.r() > left.r() && right.g() < left.g(),
        "{left:?} {right:?}"
    );
    h.get_by_label("token norm / attention").click();
    h.run_steps(2);
    assert!(!h.state().state.layers(&cam).contains(&Layer::Heat));
    // The policy's attention: off by default; on, every patch of slot 2 (all of them here)
    // turns blue.
    assert!(!h.state().state.layers(&cam).contains(&Layer::Attention));
    h.get_by_label("policy attention").click();
    h.run_steps(2);
    assert!(h.state().state.layers(&cam).contains(&Layer::Attention));
    let plain = slotscope::gui::app::compose(&cam, &[Layer::Rgb]);
    let att = slotscope::gui::app::compose(&cam, &[Layer::Rgb, Layer::Attention]);
    assert!(
        att.pixels[0].b() > plain.pixels[0].b() + 50,
        "{:?} {:?}",
        att.pixels[0],
        plain.pixels[0]
    );
    // Opacity 0 hides an overlay; the default leaves the RGB visible beneath it.
    let mut o = slotscope::gui::state::Opacity::default();
    assert!(o.slots < 0.5 && o.segmentation < 0.5, "{o:?}");
    o.attention = 0.0;
    let hidden = slotscope::gui::app::compose_with(&cam, &[Layer::Rgb, Layer::Attention], &o);
    assert_eq!(hidden.pixels, plain.pixels);
    // The views grow with the window, by whole screen pixels per 16-pixel patch.
    let cams = std::slice::from_ref(&cam);
    let small = slotscope::gui::app::view_scale(egui::vec2(500.0, 500.0), cams, 8.0);
    let large = slotscope::gui::app::view_scale(egui::vec2(1600.0, 1400.0), cams, 8.0);
    assert!(large > small * 2.0, "{small} → {large}");
    for s in [small, large] {
        assert_eq!(
            (s * 16.0).fract(),
            0.0,
            "a patch covers {} screen pixels",
            s * 16.0
        );
    }
}
