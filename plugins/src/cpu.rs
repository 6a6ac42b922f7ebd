//! What the CPU computes natively, as libtorch and oneDNN see it, and the precision that
//! `auto` picks from it.
//!
//! libtorch dispatches its vectorised kernels to the highest instruction set the CPU has
//! (ATen's `compute_cpu_capability`: AVX512 needs AVX512 F, BW, VL and DQ with FMA; AVX2 needs
//! AVX2 and FMA), capped by `ATEN_CPU_CAPABILITY`; its bf16 matrix products go to oneDNN,
//! which runs them natively only with AVX512_BF16 or AMX-BF16 and is capped by
//! `ONEDNN_MAX_CPU_ISA`. Without native support a bf16 product is emulated: on an AVX2-only
//! CPU a bf16 step of the models is about 3x slower than fp32. So `auto` takes bf16 only
//! where the CPU has AVX512_BF16 or AMX-BF16 and neither cap rules it out, and fp32
//! elsewhere. The flags come from the kernel (`/proc/cpuinfo`, which lists AMX only when the
//! kernel enabled it) or, where that cannot be read, from the CPUID bits Rust detects.

use agdo_core::{Precision, PrecisionChoice};
use serde::Serialize;

/// The CPU and what libtorch makes of it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CpuInfo {
    /// Model name, e.g. `AMD EPYC 7B13` or `Intel(R) Xeon(R) Platinum 8481C`.
    pub model: String,
    /// Instruction-set flags that matter to libtorch, in the kernel's spelling.
    pub flags: Vec<String>,
    /// The kernel set libtorch's ATen dispatches to: `avx512`, `avx2` or `default`.
    pub aten_capability: String,
    /// `ONEDNN_MAX_CPU_ISA` when set (oneDNN's cap on the instruction set it may use).
    pub onednn_max_isa: Option<String>,
    /// Whether bf16 matrix products run natively (AVX512_BF16 or AMX-BF16, not capped off).
    pub native_bf16: bool,
}

/// oneDNN's instruction-set caps from lowest to highest (`ONEDNN_MAX_CPU_ISA` values).
const ONEDNN_ISAS: [&str; 12] = [
    "SSE41",
    "AVX",
    "AVX2",
    "AVX2_VNNI",
    "AVX2_VNNI_2",
    "AVX512_CORE",
    "AVX512_CORE_VNNI",
    "AVX512_CORE_BF16",
    "AVX10_1_512",
    "AVX512_CORE_FP16",
    "AVX10_1_512_AMX",
    "AVX512_CORE_AMX",
];

/// Flags read off the CPU that decide the dispatch.
const FLAGS: [&str; 10] =
    ["avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512dq", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8"];

impl CpuInfo {
    /// Read this machine's CPU and the environment's caps.
    pub fn detect() -> Self {
        let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
        let (model, flags) = parse_cpuinfo(&cpuinfo).unwrap_or_else(|| (String::from("unknown CPU"), detected_flags()));
        Self::from_parts(
            model,
            flags,
            std::env::var("ATEN_CPU_CAPABILITY").ok().as_deref(),
            std::env::var("ONEDNN_MAX_CPU_ISA").ok().as_deref(),
        )
    }

    /// What libtorch would make of a CPU with these flags under these caps.
    pub fn from_parts(model: String, flags: Vec<String>, aten_env: Option<&str>, onednn_env: Option<&str>) -> Self {
        let has = |f: &str| flags.iter().any(|x| x == f);
        let avx512 = ["avx512f", "avx512bw", "avx512vl", "avx512dq", "fma"].iter().all(|f| has(f));
        let avx2 = has("avx2") && has("fma");
        let best = if avx512 {
            "avx512"
        } else if avx2 {
            "avx2"
        } else {
            "default"
        };
        // ATen takes the capability it is told when the CPU has it, else its own choice.
        let aten_capability = match aten_env.map(str::to_ascii_lowercase).as_deref() {
            Some("avx512") if avx512 => "avx512",
            Some("avx2") if avx2 => "avx2",
            Some("default") => "default",
            _ => best,
        }
        .to_owned();
        let onednn_max_isa = onednn_env.map(str::to_ascii_uppercase).filter(|v| !v.is_empty());
        let bf16_isa = ONEDNN_ISAS.iter().position(|i| *i == "AVX512_CORE_BF16").unwrap_or(usize::MAX);
        let amx_isa = ONEDNN_ISAS.iter().position(|i| *i == "AVX10_1_512_AMX").unwrap_or(usize::MAX);
        let cap = match onednn_max_isa.as_deref() {
            None | Some("ALL") | Some("DEFAULT") => usize::MAX,
            Some(v) => ONEDNN_ISAS.iter().position(|i| *i == v).unwrap_or(usize::MAX),
        };
        let native_bf16 = (has("avx512_bf16") && avx512 && cap >= bf16_isa) || (has("amx_bf16") && cap >= amx_isa);
        let flags = FLAGS.iter().filter(|f| has(f)).map(|f| (*f).to_owned()).collect();
        Self { model, flags, aten_capability, onednn_max_isa, native_bf16 }
    }

    /// One line for logs and reports.
    pub fn describe(&self) -> String {
        format!(
            "{}; libtorch dispatches to {}{}; bf16 matrix products {}",
            self.model,
            self.aten_capability.to_ascii_uppercase(),
            self.onednn_max_isa.as_ref().map(|v| format!(" (oneDNN capped at {v})")).unwrap_or_default(),
            if self.native_bf16 { "native" } else { "emulated" }
        )
    }

    /// The precision to compute in for `choice`, and why; a warning when bf16 is asked for
    /// where it is emulated.
    pub fn resolve(&self, choice: PrecisionChoice) -> Resolved {
        let features = if self.flags.is_empty() { "no vector extensions".to_owned() } else { self.flags.join(" ") };
        match choice {
            PrecisionChoice::Auto if self.native_bf16 => Resolved {
                precision: Precision::Bf16,
                reason: format!("auto: bf16, the CPU has native bf16 matrix support ({features})"),
                warning: None,
            },
            PrecisionChoice::Auto => Resolved {
                precision: Precision::Fp32,
                reason: format!("auto: fp32, bf16 would be emulated on this CPU ({})", self.describe()),
                warning: None,
            },
            PrecisionChoice::Fp32 => {
                Resolved { precision: Precision::Fp32, reason: "fp32 as asked".into(), warning: None }
            }
            PrecisionChoice::Bf16 if self.native_bf16 => {
                Resolved { precision: Precision::Bf16, reason: "bf16 as asked".into(), warning: None }
            }
            PrecisionChoice::Bf16 => Resolved {
                precision: Precision::Bf16,
                reason: "bf16 as asked (emulated)".into(),
                warning: Some(format!(
                    "bf16 asked for on a CPU without native bf16 matrix support ({}): it is emulated and slower \
                     than fp32; --precision auto would take fp32",
                    self.describe()
                )),
            },
        }
    }
}

/// A precision chosen for a device.
#[derive(Debug, Clone, PartialEq)]
pub struct Resolved {
    pub precision: Precision,
    pub reason: String,
    pub warning: Option<String>,
}

/// The CPU of this machine, read once.
pub fn this_cpu() -> &'static CpuInfo {
    static CPU: std::sync::OnceLock<CpuInfo> = std::sync::OnceLock::new();
    CPU.get_or_init(CpuInfo::detect)
}

/// Model name and flags of the first processor in `/proc/cpuinfo`.
fn parse_cpuinfo(text: &str) -> Option<(String, Vec<String>)> {
    let mut model = None;
    let mut flags = None;
    for line in text.lines() {
        let Some((key, value)) = line.split_once(':') else { continue };
        match key.trim() {
            "model name" if model.is_none() => model = Some(value.trim().to_owned()),
            "flags" if flags.is_none() => flags = Some(value.split_whitespace().map(str::to_owned).collect()),
            _ => {}
        }
        if model.is_some() && flags.is_some() {
            break;
        }
    }
    Some((model.unwrap_or_else(|| "unknown CPU".into()), flags?))
}

/// The flags Rust's CPUID detection knows (AMX is not among them), for machines without
/// `/proc/cpuinfo`.
fn detected_flags() -> Vec<String> {
    let mut flags = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        let pairs = [
            ("avx2", std::arch::is_x86_feature_detected!("avx2")),
            ("fma", std::arch::is_x86_feature_detected!("fma")),
            ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
            ("avx512bw", std::arch::is_x86_feature_detected!("avx512bw")),
            ("avx512vl", std::arch::is_x86_feature_detected!("avx512vl")),
            ("avx512dq", std::arch::is_x86_feature_detected!("avx512dq")),
            ("avx512_bf16", std::arch::is_x86_feature_detected!("avx512bf16")),
        ];
        flags.extend(pairs.iter().filter(|(_, on)| *on).map(|(f, _)| (*f).to_owned()));
    }
    flags
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cpu(flags: &str, aten: Option<&str>, onednn: Option<&str>) -> CpuInfo {
        CpuInfo::from_parts("test".into(), flags.split_whitespace().map(str::to_owned).collect(), aten, onednn)
    }

    const SAPPHIRE: &str = "sse4_2 avx avx2 fma avx512f avx512dq avx512bw avx512vl avx512_bf16 amx_bf16 amx_tile";
    const ZEN3: &str = "sse4_2 avx avx2 fma";

    #[test]
    fn amx_cpus_take_bf16_and_avx2_cpus_fp32() {
        let amx = cpu(SAPPHIRE, None, None);
        assert_eq!((amx.aten_capability.as_str(), amx.native_bf16), ("avx512", true));
        assert_eq!(amx.resolve(PrecisionChoice::Auto).precision, Precision::Bf16);
        let zen = cpu(ZEN3, None, None);
        assert_eq!((zen.aten_capability.as_str(), zen.native_bf16), ("avx2", false));
        assert_eq!(zen.resolve(PrecisionChoice::Auto).precision, Precision::Fp32);
        // AVX512 without bf16 (Skylake) emulates bf16 too.
        let skylake = cpu("avx2 fma avx512f avx512dq avx512bw avx512vl", None, None);
        assert_eq!((skylake.aten_capability.as_str(), skylake.native_bf16), ("avx512", false));
    }

    #[test]
    fn the_environment_caps_what_libtorch_uses() {
        let capped = cpu(SAPPHIRE, Some("avx2"), Some("AVX2"));
        assert_eq!((capped.aten_capability.as_str(), capped.native_bf16), ("avx2", false));
        assert_eq!(capped.resolve(PrecisionChoice::Auto).precision, Precision::Fp32);
        // Below AMX but with AVX512_BF16 still native; a capability the CPU lacks is ignored.
        assert!(cpu(SAPPHIRE, None, Some("avx512_core_bf16")).native_bf16);
        assert!(!cpu(SAPPHIRE, None, Some("AVX512_CORE")).native_bf16);
        assert_eq!(cpu(ZEN3, Some("avx512"), None).aten_capability, "avx2");
        assert!(cpu(SAPPHIRE, None, Some("ALL")).native_bf16);
    }

    #[test]
    fn bf16_where_it_is_emulated_works_but_warns() {
        let zen = cpu(ZEN3, None, None);
        let r = zen.resolve(PrecisionChoice::Bf16);
        assert_eq!(r.precision, Precision::Bf16);
        assert!(r.warning.as_deref().is_some_and(|w| w.contains("emulated")), "{r:?}");
        assert!(cpu(SAPPHIRE, None, None).resolve(PrecisionChoice::Bf16).warning.is_none());
        assert_eq!(zen.resolve(PrecisionChoice::Fp32).precision, Precision::Fp32);
    }

    #[test]
    fn cpuinfo_is_parsed() {
        let text = "processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC 7B13\nflags\t\t: fpu avx2 fma\n\nprocessor\t: 1\n";
        let (model, flags) = parse_cpuinfo(text).unwrap();
        assert_eq!(model, "AMD EPYC 7B13");
        assert_eq!(flags, vec!["fpu", "avx2", "fma"]);
        assert!(parse_cpuinfo("nothing here").is_none());
    }
}
