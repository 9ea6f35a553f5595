// Shared by every kernel; pipelines.rs prepends it to each kernel's source (WGSL has no
// #include). Module-scope declarations may come in any order, so `Params`, declared by each
// kernel after this text, is usable here.

// Parameters are read through workgroup memory: lavapipe specialises (recompiles) a shader
// on uniform values that steer control flow, which costs ~65 ms a dispatch.
@group(0) @binding(0) var<uniform> pu: Params;
var<workgroup> p_wg: Params;
var<private> p: Params;

fn load_params(li: u32) {
    if (li == 0u) { p_wg = pu; }
    p = workgroupUniformLoad(&p_wg);
}
