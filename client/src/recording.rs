//! Reading MCAP recordings (`--record DIR`): each recorded request with the answer the server
//! gave then, and the `evadrive` metadata.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use evadrive_proto::planner as pb;
use evadrive_proto::recording::{files_in, TOPIC_ERROR, TOPIC_REQUEST, TOPIC_RESPONSE};
use prost::Message;

use crate::scenes::NamedScene;

/// One recorded scene: the request, and the answer the server gave then.
#[derive(Clone, Debug)]
pub struct Recorded {
    pub file: PathBuf,
    pub sequence: u32,
    pub log_time: u64,
    pub request: pb::PlanRequest,
    pub response: Option<pb::PlanResponse>,
    pub error: Option<pb::PlanError>,
}

/// A recording: its scenes in file and sequence order, and the `evadrive` metadata record.
#[derive(Clone, Debug, Default)]
pub struct Recording {
    pub scenes: Vec<Recorded>,
    pub metadata: BTreeMap<String, String>,
}

/// The `.mcap` files of a path: the file itself, or every one in a folder (sorted).
pub fn mcap_files(path: &Path) -> Result<Vec<PathBuf>> {
    if path.is_dir() {
        let v = files_in(path).with_context(|| format!("listing {}", path.display()))?;
        if v.is_empty() {
            bail!("{} holds no .mcap files", path.display());
        }
        Ok(v)
    } else {
        Ok(vec![path.to_path_buf()])
    }
}

/// Reads a recording (a file, or a folder of rotated files).
pub fn read_recording(path: &Path) -> Result<Recording> {
    let mut rec = Recording::default();
    for file in mcap_files(path)? {
        let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
        for r in mcap::read::LinearReader::new_with_options(
            &bytes,
            mcap::read::Options::IgnoreEndMagic.into(),
        )
        .with_context(|| format!("{} is not an MCAP file", file.display()))?
        {
            match r {
                Ok(mcap::records::Record::Metadata(m)) if m.name == "evadrive" => {
                    rec.metadata.extend(m.metadata)
                }
                Ok(_) => {}
                // A file still being written (or cut short) ends in a partial record; the reader
                // would report it again and again.
                Err(_) => break,
            }
        }
        let mut by_seq: BTreeMap<u32, Recorded> = BTreeMap::new();
        let mut answers = Vec::new();
        let stream = mcap::MessageStream::new_with_options(
            &bytes,
            mcap::read::Options::IgnoreEndMagic.into(),
        )
        .with_context(|| format!("{} is not an MCAP file", file.display()))?;
        for m in stream {
            let m = match m {
                Ok(m) => m,
                // A file cut short (the server was killed): keep what was read.
                Err(e) => {
                    eprintln!("warning: {}: {e}; reading what came before", file.display());
                    break;
                }
            };
            match m.channel.topic.as_str() {
                TOPIC_REQUEST => {
                    let request = pb::PlanRequest::decode(m.data.as_ref())
                        .with_context(|| format!("{}: a bad PlanRequest", file.display()))?;
                    by_seq.insert(
                        m.sequence,
                        Recorded {
                            file: file.clone(),
                            sequence: m.sequence,
                            log_time: m.log_time,
                            request,
                            response: None,
                            error: None,
                        },
                    );
                }
                TOPIC_RESPONSE | TOPIC_ERROR => {
                    answers.push((m.channel.topic.clone(), m.sequence, m.data.into_owned()))
                }
                _ => {}
            }
        }
        for (topic, seq, data) in answers {
            let Some(r) = by_seq.get_mut(&seq) else {
                continue;
            };
            if topic == TOPIC_RESPONSE {
                r.response = Some(pb::PlanResponse::decode(data.as_slice())?);
            } else {
                r.error = Some(pb::PlanError::decode(data.as_slice())?);
            }
        }
        rec.scenes.extend(by_seq.into_values());
    }
    Ok(rec)
}

/// Scenes of a recording, as scene sources for `plan` and the load generator.
pub fn recorded_scenes(path: &Path) -> Result<Vec<NamedScene>> {
    let rec = read_recording(path)?;
    let v: Vec<NamedScene> = rec
        .scenes
        .into_iter()
        .filter_map(|r| {
            r.request.scene.map(|scene| NamedScene {
                name: format!("{}#{}", r.file.display(), r.sequence),
                scene,
            })
        })
        .collect();
    if v.is_empty() {
        bail!("{} holds no recorded requests", path.display());
    }
    Ok(v)
}
