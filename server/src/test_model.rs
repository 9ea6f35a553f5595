//! The `tiny` model's dimensions, for the unit tests of validation and decoding.
use crate::errors::ServeError;
use crate::model::{RequestLimits, ServedModel};

pub fn tiny() -> ServedModel {
    let manifest: evadrive_engine::Manifest =
        serde_json::from_slice(include_bytes!("../../models/tiny/manifest.json")).unwrap();
    ServedModel {
        presets: manifest
            .presets
            .iter()
            .map(|(k, w)| (k.clone(), w.map(|x| x as f32)))
            .collect(),
        manifest,
        generation: 0,
        limits: RequestLimits {
            max_batch: 8,
            max_queue: 64,
            max_message_bytes: 1 << 20,
            max_kserve_message_bytes: 8 << 20,
            max_stream_inflight: 4,
        },
    }
}

/// The field an INVALID_ARGUMENT error names (panics on any other error).
pub fn field_of(e: ServeError) -> String {
    match e {
        ServeError::Invalid { field, .. } => field,
        other => panic!("not INVALID_ARGUMENT: {other}"),
    }
}
