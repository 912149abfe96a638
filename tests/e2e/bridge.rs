//! The pyo3 bridge: determinism, conventions, and the taxonomy on real episodes.

use super::*;

#[test]
fn same_seed_and_actions_give_identical_observations() {
    let actions = plan_expert(EnvId::PickCube, 10002)
        .unwrap()
        .expect("a plan");
    let mut config = SimConfig::new(EnvId::PickCube);
    config.resolution = 128;
    let mut sim = Sim::new(config).unwrap();
    let run = |sim: &mut Sim| {
        let mut obs = vec![sim.reset(10002).unwrap()];
        for a in &actions[..30] {
            obs.push(sim.step(a).unwrap());
        }
        (obs, sim.state().unwrap())
    };
    let (a, sa) = run(&mut sim);
    sim.reset(10007).unwrap(); // another episode in between
    let (b, sb) = run(&mut sim);
    assert_eq!(sa, sb, "simulator states differ");
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.qpos, y.qpos);
        assert_eq!(x.tcp, y.tcp);
        for (cx, cy) in x.cameras.iter().zip(&y.cameras) {
            assert!(
                cx.rgb == cy.rgb,
                "{} rgb differs at step {}",
                cx.name,
                x.elapsed_steps
            );
            assert!(
                cx.segmentation == cy.segmentation,
                "{} segmentation differs",
                cx.name
            );
        }
    }
    // Different seeds do differ.
    let other = sim.reset(10003).unwrap();
    assert_ne!(other.goal, a[0].goal);
}

#[test]
fn bridge_observation_matches_the_simulator_conventions() {
    let mut sim = Sim::new(SimConfig::new(EnvId::StackCube)).unwrap();
    let obs = sim.reset(10000).unwrap();
    assert_eq!(obs.cameras.len(), 2);
    assert_eq!(obs.cameras[0].name, "base_camera");
    assert_eq!(obs.cameras[1].name, "side_camera");
    for c in &obs.cameras {
        assert_eq!((c.width(), c.height()), (224, 224));
        assert_eq!(c.rgb.len(), 224 * 224 * 3);
        assert_eq!(c.segmentation.len(), 224 * 224);
        // fov π/2 at 224²: fx = fy = 112, principal point at the centre.
        let ([fx, fy], [cx, cy]) = c.camera.focal_and_principal();
        assert!(
            (fx - 112.0).abs() < 1e-3
                && (fy - 112.0).abs() < 1e-3
                && (cx - 112.0).abs() < 1e-3
                && (cy - 112.0).abs() < 1e-3
        );
        // The StackCube goal (cubeB + 4 cm) is in view of both cameras.
        assert!(c
            .camera
            .project(obs.goal.map(f64::from))
            .unwrap()
            .in_image(224, 224));
    }
    assert!(!obs.is_grasped && !obs.success && obs.elapsed_steps == 0);
    assert!(sim
        .segmentation()
        .segments
        .iter()
        .any(|s| s.name == "cubeB"));
    let a = [0.0f32; 8];
    let mut bad = a;
    bad[2] = f32::NAN;
    assert!(sim.step(&bad).unwrap_err().to_string().contains("finite"));
}

#[test]
fn taxonomy_on_real_episodes_through_the_bridge() {
    use slotscope_core::taxonomy::{classify, Label, Thresholds};
    let th =
        slotscope::session::load_thresholds(&slotscope::session::default_thresholds()).unwrap();
    assert_eq!(
        th,
        Thresholds::default(),
        "the committed config and the defaults agree"
    );
    let seed = 10004;
    let actions = plan_expert(EnvId::PickCube, seed).unwrap().expect("a plan");
    let mut config = SimConfig::new(EnvId::PickCube);
    config.resolution = 128;
    let mut sim = Sim::new(config).unwrap();

    let expert = classify(&rollout(&mut sim, seed, &actions, |_, _, _| {}), &th).unwrap();
    assert_eq!(expert.label, Label::Success, "{expert:?}");

    let never_closed = rollout(&mut sim, seed, &actions, |_, _, a| a[7] = 1.0);
    let c = classify(&never_closed, &th).unwrap();
    assert_eq!(c.label, Label::NoGrasp, "{c:?}");

    // Open the gripper 3 steps after the first grasp and keep it open.
    let mut grasped_at = None;
    let dropped = rollout(&mut sim, seed, &actions, |t, obs, a| {
        if obs.is_grasped && grasped_at.is_none() {
            grasped_at = Some(t);
        }
        if grasped_at.is_some_and(|g| t >= g + 3) {
            a[7] = 1.0;
        }
    });
    let c = classify(&dropped, &th).unwrap();
    assert_eq!(c.label, Label::Drop, "{c:?}");
    assert!(c.deciding_step.unwrap() > grasped_at.unwrap(), "{c:?}");
}
