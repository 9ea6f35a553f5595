//! What a reader of the server's MCAP recordings (`--record DIR`) needs to find its way: the
//! topic names and the file listing. The server's `record` module writes them.
use std::path::{Path, PathBuf};

pub const TOPIC_REQUEST: &str = "/evadrive/request";
pub const TOPIC_RESPONSE: &str = "/evadrive/response";
pub const TOPIC_ERROR: &str = "/evadrive/error";
pub const TOPIC_SCENE: &str = "/evadrive/scene";
pub const TOPIC_TRACE: &str = "/evadrive/trace";

/// Files in `dir` the recorder wrote, oldest first.
pub fn files_in(dir: &Path) -> std::io::Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    v.sort();
    Ok(v)
}
