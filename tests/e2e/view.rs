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

/// A port whose successor is free too (the viewer's gRPC port is the next one), so a
/// server left by another process cannot answer in ours.
fn free_pair() -> u16 {
    for _ in 0..50 {
        let a = std::net::TcpListener::bind(("127.0.0.1", 0)).unwrap();
        let port = a.local_addr().unwrap().port();
        if port < u16::MAX && std::net::TcpListener::bind(("127.0.0.1", port + 1)).is_ok() {
            return port;
        }
    }
    panic!("no two free neighbouring ports on 127.0.0.1");
}

/// Waits (up to a minute) until `port` accepts connections.
fn wait_for(port: u16, what: &str) {
    let start = std::time::Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            start.elapsed().as_secs() < 60,
            "the web viewer's {what} port {port} did not open"
        );
        std::thread::sleep(std::time::Duration::from_millis(250));
    }
}

struct Killed(std::process::Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Headless Chromium driven over the DevTools protocol on a pipe (`--remote-debugging-pipe`:
/// it reads NUL-ended JSON commands on fd 3 and answers on fd 4), one page open.
struct Browser {
    _child: Killed,
    commands: std::io::PipeWriter,
    answers: std::io::BufReader<std::io::PipeReader>,
    session: String,
    next: u64,
}

impl Browser {
    fn open(chromium: &std::path::Path, profile: &std::path::Path, url: &str) -> Browser {
        use std::os::fd::AsRawFd;
        use std::os::unix::process::CommandExt;
        let (their_commands, commands) = std::io::pipe().unwrap();
        let (answers, their_answers) = std::io::pipe().unwrap();
        let (r, w) = (their_commands.as_raw_fd(), their_answers.as_raw_fd());
        let mut cmd = std::process::Command::new(chromium);
        cmd.args([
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
            "--remote-debugging-pipe",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(profile.with_extension("log")).unwrap());
        // SAFETY: only fcntl and dup2 between fork and exec. Both ends are first copied above
        // fd 10, so neither is overwritten by the other's dup2, and dup2 onto 3 and 4 clears
        // close-on-exec (which a dup2 of an fd onto itself would not).
        unsafe {
            cmd.pre_exec(move || {
                let (r, w) = (
                    libc::fcntl(r, libc::F_DUPFD, 10),
                    libc::fcntl(w, libc::F_DUPFD, 10),
                );
                if r < 0 || w < 0 || libc::dup2(r, 3) < 0 || libc::dup2(w, 4) < 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = Killed(cmd.spawn().expect("cannot start chromium"));
        drop((their_commands, their_answers));
        let mut b = Browser {
            _child: child,
            commands,
            answers: std::io::BufReader::new(answers),
            session: String::new(),
            next: 0,
        };
        let target = b.call("Target.createTarget", serde_json::json!({"url": url}));
        let target = target["targetId"].as_str().unwrap().to_string();
        let s = b.call(
            "Target.attachToTarget",
            serde_json::json!({"targetId": target, "flatten": true}),
        );
        b.session = s["sessionId"].as_str().unwrap().to_string();
        b
    }

    /// Sends one command (to the page once attached) and returns its result; events that
    /// arrive first are skipped.
    fn call(&mut self, method: &str, params: serde_json::Value) -> serde_json::Value {
        use std::io::BufRead;
        self.next += 1;
        let mut msg = serde_json::json!({"id": self.next, "method": method, "params": params});
        if !self.session.is_empty() {
            msg["sessionId"] = self.session.clone().into();
        }
        let mut bytes = serde_json::to_vec(&msg).unwrap();
        bytes.push(0);
        self.commands.write_all(&bytes).unwrap();
        loop {
            let mut buf = Vec::new();
            let n = self.answers.read_until(0, &mut buf).unwrap();
            assert!(n > 0, "chromium closed its DevTools pipe during {method}");
            buf.pop();
            let v: serde_json::Value = serde_json::from_slice(&buf).unwrap();
            if v["id"].as_u64() == Some(self.next) {
                assert!(v.get("error").is_none(), "{method}: {}", v["error"]);
                return v["result"].clone();
            }
        }
    }

    /// The page as PNG bytes.
    fn screenshot(&mut self) -> Vec<u8> {
        use base64::Engine;
        let r = self.call(
            "Page.captureScreenshot",
            serde_json::json!({"format": "png"}),
        );
        base64::engine::general_purpose::STANDARD
            .decode(r["data"].as_str().unwrap())
            .unwrap()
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

    let port = free_pair();
    let mut server = Killed(
        bin()
            .args([
                "view",
                rrd.to_str().unwrap(),
                "--web",
                "--port",
                &port.to_string(),
            ])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_for(port + 1, "gRPC");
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
    let url = format!(
        "http://127.0.0.1:{port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{}%2Fproxy",
        port + 1
    );
    // The viewer compiles its WebAssembly and starts in real time (tens of seconds on two
    // busy cores), which `--screenshot` with a virtual-time budget does not wait for: the
    // page is driven over the DevTools protocol instead, and looked at every few seconds
    // until the viewer shows or five minutes have passed.
    let mut page = Browser::open(chromium, &dir.join("profile"), &url);
    let shot = dir.join("viewer.png");
    let start = std::time::Instant::now();
    let (mut light, mut wood) = (0.0, 0.0);
    while start.elapsed().as_secs() < 300 {
        std::thread::sleep(std::time::Duration::from_secs(3));
        assert!(
            server.0.try_wait().unwrap().is_none(),
            "the web viewer's server ended"
        );
        std::fs::write(&shot, page.screenshot()).unwrap();
        // Rerun's loading screen is one dark colour; the loaded viewer's panels are mostly
        // light, and once the recording's data has arrived its camera views show the
        // simulator's wooden table (warm pixels: red > green > blue), which nothing else
        // on the page has.
        let img = image::open(&shot).unwrap().to_rgb8();
        let n = (img.width() * img.height()) as f64;
        let share = |f: &dyn Fn([i32; 3]) -> bool| {
            img.pixels().filter(|p| f(p.0.map(i32::from))).count() as f64 / n
        };
        light = share(&|[r, g, b]| r + g + b > 600);
        wood = share(&|[r, g, b]| r > g + 30 && g > b + 20);
        if light > 0.3 && wood > 0.02 {
            break;
        }
    }
    drop(page);
    drop(server);
    assert!(
        light > 0.3 && wood > 0.02,
        "the viewer did not render the recording in {:.0} s ({:.0} % light pixels, {:.1} % of \
         the table's): {} (Chromium's log: {})",
        start.elapsed().as_secs_f64(),
        light * 100.0,
        wood * 100.0,
        shot.display(),
        dir.join("profile.log").display()
    );
}

#[test]
fn record_serve_streams_the_episodes_live_into_the_web_viewer() {
    let dir = scratch("record-serve");
    let port = free_pair();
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
