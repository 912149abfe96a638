//! A `.rrd` file shared by several recordings.

use anyhow::{Context, Result};
use rerun::sink::{FileSink, LogSink, SinkFlushError};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// The output file, written under a temporary name beside it until the first episode is
/// flushed ([`crate::files::Staged`]): a run that fails before that (a bad checkpoint, a bad
/// resolution) leaves an existing recording untouched. Creating it probes writability, so an
/// unwritable path fails before any simulation starts. The footer is written when the last
/// handle is dropped.
#[derive(Clone)]
pub struct RrdFile {
    // Field order: the sink (and its footer) is dropped before an unpromoted stage is removed.
    sink: Arc<FileSink>,
    stage: Arc<crate::files::Staged>,
    path: PathBuf,
}

impl RrdFile {
    pub fn create(path: &Path) -> Result<RrdFile> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| {
                format!("cannot create the folder for --out {}", path.display())
            })?;
        }
        if path.is_dir() {
            anyhow::bail!(
                "--out {} is a folder: give a .rrd file path",
                path.display()
            );
        }
        let stage = crate::files::Staged::new(path);
        // Probe writability ourselves: the sink would only log a failure on its thread.
        std::fs::File::create(stage.path()).with_context(|| {
            format!(
                "cannot write --out {}: choose a writable path",
                path.display()
            )
        })?;
        let sink = FileSink::new(stage.path())
            .with_context(|| format!("cannot open --out {}", path.display()))?;
        Ok(RrdFile {
            sink: Arc::new(sink),
            stage: Arc::new(stage),
            path: path.to_owned(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A sink for one more recording stream into this file.
    pub fn handle(&self) -> Box<dyn LogSink> {
        Box::new(Shared(self.sink.clone()))
    }

    /// Copies the recordings of another `.rrd` file whose recording id `keep` accepts into
    /// this one (shard merges keep all; a resumed eval drops episodes it runs again).
    pub fn append_rrd(&self, path: &Path, keep: impl Fn(&str) -> bool) -> Result<()> {
        use rerun::external::re_log_encoding::DecoderApp;
        let f =
            std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
        for msg in DecoderApp::decode_lazy(std::io::BufReader::new(f)) {
            let msg = msg.with_context(|| format!("{}: not a readable .rrd", path.display()))?;
            if keep(msg.store_id().recording_id().as_str()) {
                self.sink.send(msg);
            }
        }
        Ok(())
    }

    /// Writes what a [`Deferred`] episode holds (after its `EpisodeLog::end`).
    pub fn commit(&self, deferred: &Deferred) {
        let msgs = std::mem::take(&mut *deferred.0.lock().unwrap());
        self.sink.send_all(msgs);
    }

    /// Fails while there is still room to stop cleanly when the file's device is nearly full:
    /// Rerun's writer thread dies on ENOSPC and the log calls after it wait forever.
    pub fn check_space(&self) -> Result<()> {
        const MARGIN: u64 = 16 << 20;
        match crate::files::free_bytes(&self.path) {
            Some(free) if free < MARGIN => anyhow::bail!(
                "cannot write {}: no space left on the device (ENOSPC; {} KiB free, slotscope stops at {} MiB): \
                 free space and run again (the episodes finished before this one are in the file)",
                self.path.display(),
                free >> 10,
                MARGIN >> 20
            ),
            _ => Ok(()),
        }
    }

    /// Waits until everything sent so far is on disk, then (the first time) moves the file
    /// to its path: from here on it holds finished work.
    pub fn flush(&self) -> Result<()> {
        self.sink
            .flush_blocking(Duration::from_secs(60))
            .map_err(|e| {
                if crate::files::disk_full(&self.path) {
                    anyhow::anyhow!(
                        "cannot write {}: no space left on the device (ENOSPC); free space and run again \
                         (the episodes before this one are in the file)",
                        self.path.display()
                    )
                } else {
                    anyhow::anyhow!("cannot write {}: {e:?}", self.path.display())
                }
            })?;
        self.stage.promote()
    }
}

/// One sink (a file, a live viewer) behind every episode's recording stream.
struct Shared<S>(Arc<S>);

impl<S: LogSink> LogSink for Shared<S> {
    fn send(&self, msg: rerun::log::LogMsg) {
        self.0.send(msg);
    }

    fn flush_blocking(&self, timeout: Duration) -> Result<(), SinkFlushError> {
        LogSink::flush_blocking(self.0.as_ref(), timeout)
    }

    fn defers_finalization_to_shutdown(&self) -> bool {
        true
    }
}

/// One episode's messages, held until the caller knows whether the file should have it
/// (`eval` keeps only the failed episodes): [`RrdFile::commit`] writes it, dropping discards.
#[derive(Clone, Default)]
pub struct Deferred(Arc<std::sync::Mutex<Vec<rerun::log::LogMsg>>>);

impl Deferred {
    pub fn handle(&self) -> Box<dyn LogSink> {
        Box::new(self.clone())
    }
}

impl LogSink for Deferred {
    fn send(&self, msg: rerun::log::LogMsg) {
        self.0.lock().unwrap().push(msg);
    }

    fn flush_blocking(&self, _timeout: Duration) -> Result<(), SinkFlushError> {
        Ok(())
    }
}

/// Where a recording goes: a `.rrd` file, or a live viewer on a local port.
pub enum Target {
    File(RrdFile),
    Viewer(u16),
}

impl Target {
    pub fn sink(&self) -> Result<Box<dyn LogSink>> {
        Ok(match self {
            Target::File(f) => f.handle(),
            Target::Viewer(port) => Box::new(rerun::sink::GrpcSink::new(
                format!("rerun+http://127.0.0.1:{port}/proxy").parse()?,
            )),
        })
    }

    /// Files batch for size, a live viewer for latency.
    pub fn batching(&self) -> rerun::log::ChunkBatcherConfig {
        match self {
            Target::File(_) => super::FILE_BATCHING,
            Target::Viewer(_) => rerun::log::ChunkBatcherConfig::LOW_LATENCY,
        }
    }
}

/// Starts the venv's Rerun viewer `exe` (rerun-sdk 0.36.3) and returns its port, or says
/// how to get one.
pub fn spawn_viewer(exe: &Path) -> Result<u16> {
    if !exe.is_file() {
        anyhow::bail!(
            "no Rerun viewer at {}: run `bash scripts/setup.sh` (it installs rerun-sdk==0.36.3), or use --out FILE.rrd",
            exe.display()
        );
    }
    let opts = rerun::SpawnOptions {
        executable_path: Some(exe.to_string_lossy().into_owned()),
        ..Default::default()
    };
    Ok(rerun::spawn(&opts)
        .map_err(|e| anyhow::anyhow!("cannot start the Rerun viewer {}: {e}", exe.display()))?
        .port)
}

/// Rerun's web viewer served over HTTP by the venv's `rerun` CLI (its assets ship with
/// rerun-sdk: no network): the page on `port`, the recording's gRPC endpoint on `port + 1`.
/// `record --serve` streams into it live, `view --web` hands it a file.
pub struct WebViewer {
    pub http: u16,
    pub grpc: u16,
    host: &'static str,
}

impl WebViewer {
    pub fn new(port: u16, public: bool) -> Result<WebViewer> {
        let grpc = port
            .checked_add(1)
            .context("--port 65535 leaves no port for gRPC")?;
        Ok(WebViewer {
            http: port,
            grpc,
            host: if public { "0.0.0.0" } else { "127.0.0.1" },
        })
    }

    /// The `rerun` arguments that serve it (after an optional file to load).
    pub fn args(&self) -> Vec<String> {
        ["--serve-web", "--bind", self.host, "--web-viewer-port"]
            .map(String::from)
            .into_iter()
            .chain([
                self.http.to_string(),
                "--port".into(),
                self.grpc.to_string(),
            ])
            .collect()
    }

    /// The page to open: the viewer, pointed at this server's recordings.
    pub fn url(&self) -> String {
        format!(
            "http://{h}:{}/?url=rerun%2Bhttp%3A%2F%2F{h}%3A{}%2Fproxy",
            self.http,
            self.grpc,
            h = self.host
        )
    }

    /// Starts the server with nothing loaded and waits until its gRPC port accepts: the
    /// sink it returns then streams into it. The server stops when the guard is dropped.
    pub fn spawn_live(&self, exe: &Path) -> Result<ServedViewer> {
        if !exe.is_file() {
            anyhow::bail!(
                "no Rerun viewer at {}: run `bash scripts/setup.sh` (it installs rerun-sdk==0.36.3)",
                exe.display()
            );
        }
        for port in [self.http, self.grpc] {
            if std::net::TcpListener::bind(("127.0.0.1", port)).is_err() {
                anyhow::bail!("port {port} is taken: pass another --port (the page uses it, gRPC the next one)");
            }
        }
        let mut child = std::process::Command::new(exe)
            .args(self.args())
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::null())
            .spawn()
            .with_context(|| format!("cannot start {}", exe.display()))?;
        let start = std::time::Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", self.grpc)).is_err() {
            if let Some(status) = child.try_wait()? {
                anyhow::bail!(
                    "the Rerun web viewer {} exited ({status}) before it served",
                    exe.display()
                );
            }
            if start.elapsed() > Duration::from_secs(60) {
                let _ = child.kill();
                anyhow::bail!(
                    "the Rerun web viewer did not open port {} within 60 s",
                    self.grpc
                );
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let sink = rerun::sink::GrpcSink::new(
            format!("rerun+http://127.0.0.1:{}/proxy", self.grpc).parse()?,
        );
        Ok(ServedViewer {
            child,
            sink: Arc::new(sink),
        })
    }
}

/// The sinks of an episode streamed into `file` and, with `record --serve`, a live viewer,
/// and their batching (live: low latency).
pub fn file_and_live(
    file: &RrdFile,
    live: Option<&ServedViewer>,
) -> (Vec<Box<dyn LogSink>>, rerun::log::ChunkBatcherConfig) {
    match live {
        Some(l) => (
            vec![file.handle(), l.handle()],
            rerun::log::ChunkBatcherConfig::LOW_LATENCY,
        ),
        None => (vec![file.handle()], super::FILE_BATCHING),
    }
}

/// A running web-viewer server; dropping it stops the server.
pub struct ServedViewer {
    child: std::process::Child,
    sink: Arc<rerun::sink::GrpcSink>,
}

impl ServedViewer {
    /// A sink for one more recording stream into the server.
    pub fn handle(&self) -> Box<dyn LogSink> {
        Box::new(Shared(self.sink.clone()))
    }

    /// Waits until the server exits by itself or `stop` is set (Ctrl-C).
    pub fn wait(&mut self, stop: &std::sync::atomic::AtomicBool) -> Result<()> {
        while !stop.load(std::sync::atomic::Ordering::SeqCst) {
            if self.child.try_wait()?.is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        Ok(())
    }
}

impl Drop for ServedViewer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
