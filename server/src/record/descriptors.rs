//! The schemas of a recording: each MCAP channel's protobuf schema is the FileDescriptorSet of
//! its message's file and that file's imports, cut from the full sets `evadrive_proto` holds.
use prost::Message;

/// The FileDescriptorSet an MCAP protobuf schema carries: `file` and everything it imports,
/// dependencies first, taken from a full encoded set.
pub fn schema_set(encoded: &[u8], file: &str) -> anyhow::Result<Vec<u8>> {
    let all = prost_types::FileDescriptorSet::decode(encoded)?;
    let mut out = Vec::new();
    fn visit(
        all: &prost_types::FileDescriptorSet,
        name: &str,
        out: &mut Vec<prost_types::FileDescriptorProto>,
    ) -> anyhow::Result<()> {
        if out.iter().any(|f| f.name() == name) {
            return Ok(());
        }
        let f = all
            .file
            .iter()
            .find(|f| f.name() == name)
            .ok_or_else(|| anyhow::anyhow!("descriptor set lacks {name}"))?;
        for d in &f.dependency {
            visit(all, d, out)?;
        }
        out.push(f.clone());
        Ok(())
    }
    visit(&all, file, &mut out)?;
    Ok(prost_types::FileDescriptorSet { file: out }.encode_to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schema_sets_hold_their_imports() {
        let fds = schema_set(
            evadrive_proto::FOXGLOVE_DESCRIPTOR_SET,
            "foxglove/SceneUpdate.proto",
        )
        .unwrap();
        let set = prost_types::FileDescriptorSet::decode(fds.as_slice()).unwrap();
        let names: Vec<_> = set.file.iter().map(|f| f.name().to_string()).collect();
        assert_eq!(names.last().unwrap(), "foxglove/SceneUpdate.proto");
        for need in [
            "google/protobuf/timestamp.proto",
            "foxglove/LinePrimitive.proto",
            "foxglove/Color.proto",
        ] {
            assert!(names.iter().any(|n| n == need), "{need} missing: {names:?}");
        }
        // Dependencies come before the files that import them.
        for (i, f) in set.file.iter().enumerate() {
            for d in &f.dependency {
                assert!(names[..i].contains(d), "{d} after {}", f.name());
            }
        }
        let p = schema_set(evadrive_proto::DESCRIPTOR_SET, "evadrive/v1/planner.proto").unwrap();
        let p = prost_types::FileDescriptorSet::decode(p.as_slice()).unwrap();
        assert_eq!(p.file.len(), 1);
    }
}
