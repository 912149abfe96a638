//! A `.rrd` file shared by several recordings.

use anyhow::{Context, Result};
use rerun::sink::{FileSink, LogSink, SinkFlushError};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// The output file. Opening it creates (truncates) the file, so an unwritable path fails
/// before any simulation starts. The footer is written when the last handle is dropped.
#[derive(Clone)]
pub struct RrdFile {
    sink: Arc<FileSink>,
    path: PathBuf,
}

impl RrdFile {
    pub fn create(path: &Path) -> Result<RrdFile> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| {
                format!("cannot create the folder for --out {}", path.display())
            })?;
        }
        // Probe writability ourselves: the sink would only log a failure on its thread.
        std::fs::File::create(path).with_context(|| {
            format!(
                "cannot write --out {}: choose a writable path",
                path.display()
            )
        })?;
        let sink =
            FileSink::new(path).with_context(|| format!("cannot open --out {}", path.display()))?;
        Ok(RrdFile {
            sink: Arc::new(sink),
            path: path.to_owned(),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A sink for one more recording stream into this file.
    pub(crate) fn handle(&self) -> Box<dyn LogSink> {
        Box::new(SharedFileSink(self.sink.clone()))
    }

    /// Waits until everything sent so far is on disk.
    pub fn flush(&self) -> Result<()> {
        self.sink
            .flush_blocking(Duration::from_secs(60))
            .map_err(|e| anyhow::anyhow!("flushing {}: {e:?}", self.path.display()))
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
