//! What the `evadrive-client` CLI and the load generator share: connecting (`connect.rs`), scene
//! sources (`scenes.rs`: the default scene set, JSON files; `recording.rs`: MCAP recordings),
//! and comparing answers (`compare.rs`).
mod compare;
mod connect;
mod recording;
mod scenes;

pub use compare::{canonical, difference};
pub use connect::{
    connect, connect_with, describe_status, endpoint_url, planner, request, Planner, Tls,
};
pub use evadrive_proto::planner as pb;
pub use evadrive_proto::recording::{TOPIC_ERROR, TOPIC_REQUEST, TOPIC_RESPONSE, TOPIC_SCENE};
pub use recording::{mcap_files, read_recording, recorded_scenes, Recorded, Recording};
pub use scenes::{default_scene_dir, default_scenes, json_scene, NamedScene};
