//! The served model's name and the names of its inputs and outputs, in the order the metadata
//! lists them.

pub const MODEL_NAME: &str = "evadrive";

/// The inputs a request may carry (`ego_status`, `history` and `image_features` it must).
pub const INPUT_NAMES: [&str; 7] = [
    "ego_status",
    "history",
    "image_features",
    "preference",
    "iterations",
    "guidance",
    "seed",
];

pub const OUTPUT_NAMES: [&str; 7] = [
    "trajectory",
    "final_index",
    "final_rewards",
    "candidates",
    "rewards",
    "pareto_rank",
    "crowding_distance",
];
