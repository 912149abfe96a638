//! `slotscope view --web`: Rerun's web viewer served from this machine, loaded in a real
//! headless Chromium (Debian's package; scripts/setup.sh installs it).

use super::*;
use std::io::{Read, Write};

/// GET `/` on localhost:`port`; the status line and body, once it answers.
fn get(port: u16) -> Option<String> {
    let mut s = std::net::TcpStream::connect(("127.0.0.1", port)).ok()?;
    s.write_all(b"GET / HTTP/1.0\r\nHost: localhost\r\n\r\n")
        .ok()?;
    let mut out = String::new();
    s.read_to_string(&mut out).ok()?;
    Some(out)
}

struct Killed(std::process::Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

#[test]
fn the_web_viewer_serves_a_recording_that_headless_chromium_renders() {
    let dir = scratch("view-web");
    let rrd = dir.join("one.rrd");
    let o = run(&[
        "record",
        "--policy",
        "expert",
        "--no-encoder",
        "--episodes",
        "1",
        "--max-steps",
        "20",
        "--out",
        rrd.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o));
    let o = run(&["view", dir.join("missing.rrd").to_str().unwrap()]);
    assert!(
        !o.status.success() && text(&o).contains("no such recording"),
        "{}",
        text(&o)
    );

    let port = 9500 + (std::process::id() % 400) as u16 * 2;
    let server = Killed(
        bin()
            .args([
                "view",
                rrd.to_str().unwrap(),
                "--web",
                "--port",
                &port.to_string(),
            ])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let start = std::time::Instant::now();
    let page = loop {
        if let Some(p) = get(port) {
            break p;
        }
        assert!(
            start.elapsed().as_secs() < 60,
            "the web viewer did not answer on port {port}"
        );
        std::thread::sleep(std::time::Duration::from_millis(250));
    };
    assert!(
        page.starts_with("HTTP/1.1 200") || page.starts_with("HTTP/1.0 200"),
        "{}",
        &page[..200.min(page.len())]
    );
    assert!(page.contains("Rerun"), "not Rerun's web viewer");

    let chromium = std::path::Path::new("/usr/bin/chromium");
    if !chromium.is_file() {
        eprintln!("SKIPPED the browser half: no /usr/bin/chromium (apt-get install chromium; scripts/setup.sh does)");
        return;
    }
    let shot = dir.join("viewer.png");
    let url = format!(
        "http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{}%2Fproxy",
        port + 1
    );
    // The viewer compiles its WebAssembly on first load (tens of seconds on two busy cores):
    // up to three looks, the profile (and its code cache) kept between them.
    let mut share = 0.0;
    for budget in [30_000, 60_000, 90_000] {
        let o = std::process::Command::new(chromium)
            .args([
                "--headless=new",
                "--no-sandbox",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                "--disable-quic",
                "--no-first-run",
                "--disable-background-networking",
                "--disable-component-update",
                "--disable-sync",
                "--window-size=1400,900",
            ])
            .arg(format!("--virtual-time-budget={budget}"))
            .arg(format!("--user-data-dir={}", dir.join("profile").display()))
            .arg(format!("--screenshot={}", shot.display()))
            .arg(&url)
            .output()
            .unwrap();
        assert!(shot.is_file(), "no screenshot: {}", text(&o));
        // Rerun's loading screen is one dark colour; the loaded viewer (panels, the
        // recording's blueprint and episode list) is mostly light.
        let img = image::open(&shot).unwrap().to_rgb8();
        let light = img
            .pixels()
            .filter(|p| p.0.iter().map(|&c| c as u32).sum::<u32>() > 600)
            .count();
        share = light as f64 / (img.width() * img.height()) as f64;
        if share > 0.3 {
            break;
        }
    }
    drop(server);
    assert!(
        share > 0.3,
        "the viewer did not render the recording ({:.0} % light pixels): {}",
        share * 100.0,
        shot.display()
    );
}
