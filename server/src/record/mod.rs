//! MCAP recording of every admitted request and its answer (`--record DIR`).
//!
//! The request path only moves what it already has into a [`PlanRecord`] and `try_send`s it to
//! a bounded channel; a writer thread turns it into MCAP messages. A full channel drops the
//! record and counts it in `evadrive_record_dropped_total{reason="queue_full"}`, so recording
//! never blocks or slows a request beyond that copy.
//!
//! Each file holds, per scene (the MCAP `sequence` ties the three together):
//! - `/evadrive/request` (`evadrive.v1.PlanRequest`): what the caller sent. A KServe scene is
//!   recorded as its native equivalent (f32 features, the preset or weights it resolved to).
//! - `/evadrive/response` (`evadrive.v1.PlanResponse`) or `/evadrive/error`
//!   (`evadrive.v1.PlanError`): the answer as the native API gives it.
//! - `/evadrive/scene` (`foxglove.SceneUpdate`): the plan as a picture in the ego frame.
//! - `/evadrive/trace` (`evadrive.v1.TraceContext`), with `--otlp-endpoint` only: the
//!   OpenTelemetry trace id and request span id the scene was served under (the channel is
//!   added to a file with its first such message).
//!
//! Log time is the request's arrival (wall clock); publish time is when its answer was ready.
//! Schemas are protobuf FileDescriptorSets (the message's file and its imports), so standard
//! MCAP tools decode every message. Files rotate by size and age; chunks are compressed
//! (`--record-compression`, zstd by default).
//!
//! The parts, in the order a record travels: `capture.rs` (the request path's side: [`Pending`]
//! and the [`Recorder`]'s channel), `plan_record.rs` (what crosses the channel), `writer.rs`
//! (the writer thread: rotation, retention, back-off), `mcap_file.rs` (one file: schemas,
//! channels, metadata, byte count), `scene.rs` (the Foxglove picture), `exact_weights.rs` (the
//! bit-exact weights of rebuilt requests) and `descriptors.rs` (schema subsetting). The topic
//! names and the file listing are `evadrive_proto::recording`, which readers share.
mod capture;
mod descriptors;
mod exact_weights;
mod mcap_file;
mod plan_record;
mod scene;
mod writer;

pub use capture::{native_equivalent, Origin, Pending, Recorder};
pub use descriptors::schema_set;
pub use evadrive_proto::recording::{
    files_in, TOPIC_ERROR, TOPIC_REQUEST, TOPIC_RESPONSE, TOPIC_SCENE, TOPIC_TRACE,
};
pub use exact_weights::weights_normalising_to;
pub use mcap_file::{chunk_bytes, CHUNK_BYTES};
pub use plan_record::PlanRecord;
pub use scene::{EGO_RGBA, FINAL_RGBA, FRAME, FRONT_RGBA, HISTORY_RGBA, OTHER_RGBA};
pub use writer::Options;
