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
    // up to five looks, the profile (and its code cache) kept between them.
    let mut share = 0.0;
    for budget in [30_000, 60_000, 120_000, 240_000, 480_000] {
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

#[test]
fn record_serve_streams_the_episodes_live_into_the_web_viewer() {
    let dir = scratch("record-serve");
    let port = 9100 + (std::process::id() % 190) as u16 * 2;
    let rrd = dir.join("live.rrd");
    let mut child = Killed(
        bin()
            .args([
                "record",
                "--policy",
                "expert",
                "--no-encoder",
                "--episodes",
                "2",
                "--max-steps",
                "8",
                "--serve",
                "--port",
                &port.to_string(),
                "--out",
                rrd.to_str().unwrap(),
            ])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    // Both episodes streamed: the command says it is still serving.
    let mut stdout = std::io::BufReader::new(child.0.stdout.take().unwrap());
    let mut seen = String::new();
    loop {
        let mut line = String::new();
        let n = std::io::BufRead::read_line(&mut stdout, &mut line).unwrap();
        assert!(n > 0, "record --serve ended early: {seen}");
        seen.push_str(&line);
        if line.starts_with("still serving at http://127.0.0.1:") {
            break;
        }
    }
    let page = get(port).expect("the page");
    assert!(page.contains("Rerun"), "not Rerun's web viewer");
    // What a viewer connecting now receives: the server's copy of both recordings, fetched
    // by the venv's rerun CLI from the gRPC endpoint the page uses.
    let got = dir.join("got");
    std::fs::create_dir_all(&got).unwrap();
    let url = format!("rerun+http://127.0.0.1:{}/proxy", port + 1);
    // `download` ends by itself after a one-recording stream; with more it keeps listening,
    // so it is stopped (Ctrl-C, which makes it finish its file) once it had time to fetch.
    let o = std::process::Command::new("timeout")
        .args(["-s", "INT", "30"])
        .arg(rerun_cli())
        .args(["download", url.as_str(), "-o", got.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        matches!(o.status.code(), Some(0 | 124 | 130)),
        "rerun download: {}",
        text(&o)
    );
    let file = std::fs::read_dir(&got)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|x| x == "rrd"))
        .expect("a downloaded .rrd");
    let live = recordings(&file);
    assert_eq!(live.len(), 2, "the live stream lacks an episode");
    let file_copy = recordings(&rrd);
    assert_eq!(
        file_copy.len(),
        2,
        "and the file is written as without --serve"
    );
    for (l, f) in live.iter().zip(&file_copy) {
        assert_eq!(
            entities(l),
            entities(f),
            "the live stream holds what the file holds"
        );
    }
    // Ctrl-C stops the server and the command, successfully.
    let pid = child.0.id().to_string();
    std::process::Command::new("kill")
        .args(["-INT", &pid])
        .status()
        .unwrap();
    let status = child.0.wait().unwrap();
    assert!(status.success(), "{status}");
    assert!(get(port).is_none(), "the server outlived the command");
}
