// Row edits of one parameter (or Adam moment) buffer, for MCMC relocation and growth. Each op is
// (dst, src, kind, value bits) on rows of `stride` f32 values:
// kind 0 copies row src to row dst, kind 1 sets every value of row dst to the value, kind 2 adds it.
// The ops of one dispatch must not write a row that another op of it reads.

struct RowUniforms {
    ops: u32,
    stride: u32,
    _pad0: u32,
    _pad1: u32,
}

@group(0) @binding(0) var<storage, read> u: RowUniforms;
@group(0) @binding(1) var<storage, read_write> data: array<f32>;
@group(0) @binding(2) var<storage, read> ops: array<vec4<u32>>;

const WG_SIZE: u32 = 256u;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let flat = gid.x + gid.y * (nwg.x * WG_SIZE);
    if flat >= u.ops * u.stride {
        return;
    }
    let op = ops[flat / u.stride];
    let e = flat % u.stride;
    let dst = op.x * u.stride + e;
    let value = bitcast<f32>(op.w);
    switch op.z {
        case 0u: {
            data[dst] = data[op.y * u.stride + e];
        }
        case 1u: {
            data[dst] = value;
        }
        default: {
            data[dst] = data[dst] + value;
        }
    }
}
