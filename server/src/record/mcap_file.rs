//! One MCAP file as the writer thread writes it: the schemas and channels every file has, the
//! `evadrive` metadata record, chunking, and the byte count that rotation by size reads.
use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use evadrive_proto::recording::{
    TOPIC_ERROR, TOPIC_REQUEST, TOPIC_RESPONSE, TOPIC_SCENE, TOPIC_TRACE,
};

use crate::config::RecordCompression;
use crate::model::ServedModel;

use super::descriptors::schema_set;

/// Uncompressed bytes per MCAP chunk (mcap's default). Chunks are compressed one at a time and
/// a reader decompresses a whole chunk to get one message out, so this is the compression unit
/// and a reader's unit of random access and memory. The writer streams each chunk into the file
/// as it compresses it (only the chunk's message index is held), but a chunk is readable only
/// once closed: a killed server loses the open one. Larger chunks do not pay: from 256 KiB to
/// 16 MiB the ratio moved by under 0.5% on the demo and paper scene sets
/// (tests/recording/compression_ratio.py), as requests share little with each other; 1 MiB holds
/// about two paper-size requests (0.5 MiB of features each) or about 60 demo ones.
pub const CHUNK_BYTES: u64 = 1 << 20;

/// The chunk size for files of at most `max_bytes`: [`CHUNK_BYTES`], but at most a quarter of
/// the file (at least 4 KiB). A compressed chunk's size on disk is known only once it closes, so
/// a file overshoots `--record-max-bytes` by up to one chunk (and the summary's indexes;
/// rotation counts its repeated schemas, [`OpenFile::summary`]).
pub fn chunk_bytes(max_bytes: u64) -> u64 {
    if max_bytes == 0 {
        CHUNK_BYTES
    } else {
        CHUNK_BYTES.min((max_bytes / 4).max(4096))
    }
}

/// Counts bytes so a file can rotate by size; mcap needs Seek for its chunk headers.
pub(super) struct Counting {
    inner: BufWriter<File>,
    pos: u64,
    end: Arc<std::sync::atomic::AtomicU64>,
}

impl Write for Counting {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.inner.write(buf)?;
        self.pos += n as u64;
        self.end
            .fetch_max(self.pos, std::sync::atomic::Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

impl Seek for Counting {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        self.pos = self.inner.seek(pos)?;
        Ok(self.pos)
    }
}

pub(super) struct Channels {
    pub(super) request: u16,
    pub(super) response: u16,
    pub(super) error: u16,
    pub(super) scene: u16,
    /// `/evadrive/trace`, once a traced request is written to the file.
    pub(super) trace: Option<u16>,
}

/// The file being written.
pub(super) struct OpenFile {
    pub(super) mcap: mcap::Writer<Counting>,
    pub(super) size: Arc<std::sync::atomic::AtomicU64>,
    /// Bytes `finish` will add at least: the summary section repeats every schema (the
    /// descriptor sets, tens of KiB), so rotation by size counts them before they are written.
    pub(super) summary: u64,
    pub(super) opened: Instant,
    pub(super) path: PathBuf,
    pub(super) ch: Channels,
}

impl OpenFile {
    /// Creates `path` and writes what comes before the messages: the schemas, the channels
    /// of every file, and the metadata of the model serving now (`dims`, on `backend`).
    pub(super) fn create(
        path: PathBuf,
        compression: RecordCompression,
        max_bytes: u64,
        dims: &ServedModel,
        backend: &str,
    ) -> anyhow::Result<OpenFile> {
        let size = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let out = Counting {
            inner: BufWriter::new(File::create(&path)?),
            pos: 0,
            end: size.clone(),
        };
        use crate::config::RecordCompression as C;
        let compression = match compression {
            C::Zstd => Some(mcap::Compression::Zstd),
            C::Lz4 => Some(mcap::Compression::Lz4),
            C::None => None,
        };
        let mut mcap = mcap::WriteOptions::new()
            .compression(compression)
            // On this thread: zstd's worker threads would compete with the engine for cores.
            .compression_threads(0)
            .chunk_size(Some(chunk_bytes(max_bytes)))
            .profile("")
            .library(concat!("evadrive-server ", env!("CARGO_PKG_VERSION")))
            .create(out)?;
        let planner_fds = schema_set(evadrive_proto::DESCRIPTOR_SET, "evadrive/v1/planner.proto")?;
        let fox_fds = schema_set(
            evadrive_proto::FOXGLOVE_DESCRIPTOR_SET,
            "foxglove/SceneUpdate.proto",
        )?;
        let s_req = mcap.add_schema("evadrive.v1.PlanRequest", "protobuf", &planner_fds)?;
        let s_resp = mcap.add_schema("evadrive.v1.PlanResponse", "protobuf", &planner_fds)?;
        let s_err = mcap.add_schema("evadrive.v1.PlanError", "protobuf", &planner_fds)?;
        let s_scene = mcap.add_schema("foxglove.SceneUpdate", "protobuf", &fox_fds)?;
        let summary = (3 * planner_fds.len() + fox_fds.len()) as u64;
        let none = BTreeMap::new();
        let ch = Channels {
            request: mcap.add_channel(s_req, TOPIC_REQUEST, "protobuf", &none)?,
            response: mcap.add_channel(s_resp, TOPIC_RESPONSE, "protobuf", &none)?,
            error: mcap.add_channel(s_err, TOPIC_ERROR, "protobuf", &none)?,
            scene: mcap.add_channel(s_scene, TOPIC_SCENE, "protobuf", &none)?,
            trace: None,
        };
        let d = dims;
        let info: BTreeMap<String, String> = [
            ("model", d.name.clone()),
            // The model at the file's start; each recorded answer carries the version that
            // planned it (PlanResponse.model_version), which a reload can change mid-file.
            ("model_version", d.version.clone()),
            ("format_version", d.format_version.to_string()),
            ("backend", backend.to_string()),
            ("server_version", env!("CARGO_PKG_VERSION").to_string()),
            ("n_candidates", d.n_candidates.to_string()),
            ("n_poses", d.n_poses.to_string()),
            ("n_history", d.n_history.to_string()),
            ("n_image_tokens", d.n_image_tokens.to_string()),
            ("d_image", d.d_image.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        mcap.write_metadata(&mcap::records::Metadata {
            name: "evadrive".into(),
            metadata: info,
        })?;
        Ok(OpenFile {
            mcap,
            size,
            summary,
            opened: Instant::now(),
            path,
            ch,
        })
    }

    /// `/evadrive/trace`, added to the file with its first traced request.
    pub(super) fn trace_channel(&mut self) -> anyhow::Result<u16> {
        if let Some(c) = self.ch.trace {
            return Ok(c);
        }
        let fds = schema_set(evadrive_proto::DESCRIPTOR_SET, "evadrive/v1/record.proto")?;
        let schema = self
            .mcap
            .add_schema("evadrive.v1.TraceContext", "protobuf", &fds)?;
        let c = self
            .mcap
            .add_channel(schema, TOPIC_TRACE, "protobuf", &BTreeMap::new())?;
        Ok(*self.ch.trace.insert(c))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_are_at_most_a_quarter_of_a_file() {
        assert_eq!(chunk_bytes(0), CHUNK_BYTES);
        assert_eq!(chunk_bytes(256 << 20), CHUNK_BYTES);
        assert_eq!(chunk_bytes(30_000), 7_500);
        assert_eq!(chunk_bytes(100), 4096);
    }
}
