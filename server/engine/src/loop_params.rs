//! What the multi-round loop needs of the model, read once from it: sizes, the loop kind and its
//! constants, and the round-0 anchor vocabulary (shared by `multi_round` and the backends that
//! run the whole loop themselves).

use crate::shape::Shape;
use crate::weights::Model;

/// The loop's view of the model: its [`Shape`] (through `Deref`) and the round-0 anchor
/// vocabulary.
#[derive(Debug, Clone)]
pub struct LoopParams {
    pub shape: Shape,
    /// `anchors [N, P, 3]`, metric.
    pub vocabulary: Vec<f32>,
    /// Whether the loop (host and device) skips the network for slots the splice overwrites
    /// with exact copies (on by default; off only to measure what it saves, same answers).
    pub reuse_elites: bool,
}

impl LoopParams {
    pub fn new(model: &Model) -> LoopParams {
        LoopParams {
            shape: Shape::new(&model.manifest),
            vocabulary: model.actor("anchors").to_vec(),
            reuse_elites: true,
        }
    }
}

impl std::ops::Deref for LoopParams {
    type Target = Shape;
    fn deref(&self) -> &Shape {
        &self.shape
    }
}
