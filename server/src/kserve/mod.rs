//! KServe v2 (`inference.GRPCInferenceService`): the planner as one model whose inputs and
//! outputs are tensors with a leading batch dimension B, so Triton's clients work unchanged.
//!
//! Inputs: `ego_status FP32 [B, E]`, `history FP32 [B, M_h, 3]`,
//! `image_features FP32|FP16 [B, L, D_f]`, optional `preference FP32 [B, 5]` (balanced),
//! `iterations INT32 [B]`, `guidance INT32 [B]` (0 or absent: model default),
//! `seed UINT64 [B]` (absent: 0). Outputs (the last round): `trajectory FP32 [B, P, 3]`,
//! `final_index INT32 [B]`, `final_rewards FP32 [B, 5]`, `candidates FP32 [B, N, P, 3]`,
//! `rewards FP32 [B, N, 5]`, `pareto_rank INT32 [B, N]`, `crowding_distance FP32 [B, N]`
//! (0 off the front, +inf at its boundary).
//!
//! Two transports, one core: the gRPC service (`grpc.rs`) and HTTP/JSON (`kserve_http/`) both turn
//! what they received into an [`InferRequest`] (names, datatypes, shapes and the tensor data
//! as raw little-endian bytes or typed values) and call [`infer_traced`], which validates, plans
//! through the shared batching queue, records, counts and answers [`OutputTensor`]s.
//!
//! The parts: `schema.rs` (the model's name and its input and output names), `decode.rs` (either
//! transport's request -> validated scenes), `encode.rs` (answers -> output tensors), `infer.rs`
//! (the transport-neutral inference and metadata) and `grpc.rs` (the gRPC service).
mod decode;
#[cfg(test)]
mod decode_tests;
mod encode;
mod grpc;
mod infer;
mod schema;

pub use decode::{scenes, scenes_of, InferRequest, InputTensor, TensorData};
pub use encode::{outputs, OutputTensor};
pub use grpc::KserveService;
pub use infer::{check_model, infer_traced, model_metadata};
pub use schema::{INPUT_NAMES, MODEL_NAME, OUTPUT_NAMES};
