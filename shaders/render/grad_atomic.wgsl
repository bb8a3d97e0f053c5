// The atomic add of the backward kernels' gradient output `grad_out` (each kernel declares it as
// `array<GradAtomic>`): a native f32 atomic add where the device has one, else a compare-exchange loop
// on the bit pattern. Prepended to the backward rasterization and the camera-gradient reduction
// (composed in src/render/rasterizer/kernels.rs; `//@if` lines are kept per flag; the rules:
// src/gpu/wgsl.rs).

//@if float_atomics
alias GradAtomic = atomic<f32>;

fn grad_add(i: u32, v: f32) {
    atomicAdd(&grad_out[i], v);
}
//@else
alias GradAtomic = atomic<u32>;

fn grad_add(i: u32, v: f32) {
    var old = atomicLoad(&grad_out[i]);
    loop {
        let r = atomicCompareExchangeWeak(&grad_out[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged {
            break;
        }
        old = r.old_value;
    }
}
//@end
