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
        Box::new(SharedFileSink(self.sink.clone()))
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

struct SharedFileSink(Arc<FileSink>);

impl LogSink for SharedFileSink {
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
