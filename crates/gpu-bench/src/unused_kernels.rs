//! candle's GGUF-quantized matrix products and mixture-of-experts kernels, left out of the
//! binary. candle-kernels builds them as one static library of device code (`libmoe.a`, 33 MB
//! of SASS for sm_90) which candle-core's and candle-nn's quantized and MoE paths call; the
//! linker pulls those objects in for the references alone, although nothing the encoder or the
//! trainer runs reaches them, and the binary would not fit the 40 MiB a GPU machine's copy
//! allows. Defining each of the library's entry points here resolves the references first, so no
//! object of `libmoe.a` is linked; each aborts, naming itself, if it is ever called.
//!
//! The list is candle-kernels 0.11.1's `src/ffi.rs`; scripts/build-gpu-bench checks it still is
//! (and the binary's size catches any object that is linked again).

macro_rules! never_called {
    ($($name:ident)*) => {$(
        #[no_mangle]
        pub extern "C" fn $name() {
            eprintln!(
                "gpu-bench: candle called {}, a quantized or MoE kernel this binary leaves out \
                 (crates/gpu-bench/src/unused_kernels.rs)",
                stringify!($name)
            );
            std::process::abort();
        }
    )*};
}

never_called! {
    candle_launch_moe_align
    launch_mmq_gguf_q2_k
    launch_mmq_gguf_q3_k
    launch_mmq_gguf_q4_0
    launch_mmq_gguf_q4_1
    launch_mmq_gguf_q4_k
    launch_mmq_gguf_q5_0
    launch_mmq_gguf_q5_1
    launch_mmq_gguf_q5_k
    launch_mmq_gguf_q6_k
    launch_mmq_gguf_q8_0
    launch_mmq_quantize_q8_1_
    launch_mmvq_gguf_q2_k_bf16_plain
    launch_mmvq_gguf_q2_k_f16_plain
    launch_mmvq_gguf_q2_k_f32_plain
    launch_mmvq_gguf_q3_k_bf16_plain
    launch_mmvq_gguf_q3_k_f16_plain
    launch_mmvq_gguf_q3_k_f32_plain
    launch_mmvq_gguf_q4_0_bf16_plain
    launch_mmvq_gguf_q4_0_f16_plain
    launch_mmvq_gguf_q4_0_f32_plain
    launch_mmvq_gguf_q4_1_bf16_plain
    launch_mmvq_gguf_q4_1_f16_plain
    launch_mmvq_gguf_q4_1_f32_plain
    launch_mmvq_gguf_q4_k_bf16_plain
    launch_mmvq_gguf_q4_k_f16_plain
    launch_mmvq_gguf_q4_k_f32_plain
    launch_mmvq_gguf_q5_0_bf16_plain
    launch_mmvq_gguf_q5_0_f16_plain
    launch_mmvq_gguf_q5_0_f32_plain
    launch_mmvq_gguf_q5_1_bf16_plain
    launch_mmvq_gguf_q5_1_f16_plain
    launch_mmvq_gguf_q5_1_f32_plain
    launch_mmvq_gguf_q5_k_bf16_plain
    launch_mmvq_gguf_q5_k_f16_plain
    launch_mmvq_gguf_q5_k_f32_plain
    launch_mmvq_gguf_q6_k_bf16_plain
    launch_mmvq_gguf_q6_k_f16_plain
    launch_mmvq_gguf_q6_k_f32_plain
    launch_mmvq_gguf_q8_0_bf16_plain
    launch_mmvq_gguf_q8_0_f16_plain
    launch_mmvq_gguf_q8_0_f32_plain
    launch_mmvq_gguf_quantize_q8_1_bf16
    launch_mmvq_gguf_quantize_q8_1_f16
    launch_mmvq_gguf_quantize_q8_1_f32
    moe_gemm_gguf
    moe_gemm_gguf_prefill
    moe_gemm_wmma
}
