//! avp edge firmware for QEMU's `mps2-an386` (Cortex-M4F).
//!
//! A thin board layer over [`avp_edge::firmware::Firmware`]: UART0 carries the protocol, the
//! microphone is PCM read through semihosting, TIMER0 is the edge clock, logs are defmt over
//! semihosting. The main loop never blocks on the link: frames wait in the core's bounded
//! queue and are dropped (and counted) when it is full.
#![no_std]
#![no_main]

mod args;
mod clock;
mod microphone;
mod uart;

use avp_edge::firmware::{BoardInfo, Firmware, WireFrame};
use avp_edge::profile::{Stage, StageTimer};
use avp_edge::HOP_US;
use avp_protocol::edge_link::CostUnit;
use cortex_m_rt::entry;
use defmt_semihosting as _;
use static_cell::StaticCell;

use crate::clock::Clock;
use crate::microphone::{Microphone, Poll};
use crate::uart::Uart0;

static FIRMWARE: StaticCell<Firmware> = StaticCell::new();

/// Instructions per timer tick under `-icount shift=0` (1 ns per instruction, 25 MHz timer).
const INSTRUCTIONS_PER_TICK: u64 = 40;
/// A hop arriving this far from where the sample clock expects it re-anchors the timestamps.
const REANCHOR_US: u64 = 5_000;

#[entry]
fn main() -> ! {
    let args = args::Args::read();
    let mut clock = Clock::start(args.drift_ppm);
    let mut uart = Uart0::new();
    let Some(mut mic) = Microphone::open(args.pcm_path()) else {
        defmt::error!("cannot open the PCM stream (pass arg=pcm=PATH)");
        exit(false);
    };
    let cost_unit = if args.icount {
        CostUnit::Instructions
    } else {
        CostUnit::Cycles
    };
    let core = FIRMWARE.init(Firmware::new(BoardInfo {
        board: "mps2-an386",
        cost_unit,
    }));
    core.boot(clock.now_us());
    defmt::info!(
        "avp edge up: {} bytes of core state",
        core::mem::size_of::<Firmware>()
    );

    let mut stamps = HopStamps::default();
    let mut tx = Transmitter::default();
    let _tick = start_wakeup_tick();
    let mut checks_since_audio = 0u32;
    let mut ending = false;
    let mut profile = Profile::default();
    loop {
        let mut busy = false;
        match mic.poll() {
            Poll::Hop(hop) => {
                let t_first = stamps.next(clock.now_us());
                let start = clock.ticks();
                let mut timer = StageTicks {
                    clock: &mut clock,
                    last: start,
                    profile: &mut profile,
                };
                if core.audio_hop_timed(&hop, t_first, &mut timer).is_some() {
                    profile.hops += 1;
                }
                let ticks = clock.ticks() - start;
                core.hop_cost(hop_cost(ticks, args.icount));
                busy = true;
                checks_since_audio = 0;
            }
            // The marker comes after the last write: nothing left now means the end.
            Poll::Pending if ending => break,
            Poll::Pending => checks_since_audio += 1,
        }
        // Looking for the end marker costs a host open(): only after a quiet spell.
        if checks_since_audio >= END_CHECK_TICKS {
            checks_since_audio = 0;
            ending = mic.end_marked();
        }
        while let Some(byte) = uart.try_read() {
            core.receive(&[byte], clock.now_us());
            busy = true;
        }
        core.tick(clock.now_us());
        busy |= tx.pump(&mut uart, core);
        if !busy {
            // Sleep until the next tick: QEMU then runs its I/O (UART bytes) at once.
            cortex_m::asm::wfi();
        }
    }
    // Flush what is queued, then leave: the bench reads the exit status.
    while tx.pump(&mut uart, core) {}
    defmt::info!("audio ended: {} frames sent", core.counters().frames_sent);
    if args.profile {
        profile.report(args.icount);
    }
    exit(true)
}

/// Wake-up period while idle: bounds how late a host byte is noticed.
const WAKEUP_TICK_US: u32 = 250;
/// Idle ticks between looks for the end-of-audio marker (~100 ms).
const END_CHECK_TICKS: u32 = 400;

/// SysTick at the 25 MHz core clock, interrupting every [`WAKEUP_TICK_US`] to end a `wfi`.
fn start_wakeup_tick() -> cortex_m::peripheral::SYST {
    use cortex_m::peripheral::syst::SystClkSource;
    // SAFETY: taken once at boot; nothing else uses SysTick.
    let mut syst = unsafe { cortex_m::Peripherals::steal() }.SYST;
    syst.set_clock_source(SystClkSource::Core);
    syst.set_reload(WAKEUP_TICK_US * 25 - 1);
    syst.clear_current();
    syst.enable_interrupt();
    syst.enable_counter();
    syst
}

#[cortex_m_rt::exception]
fn SysTick() {}

/// Cost of one hop in the unit the hello announces: instructions under icount, otherwise
/// cycles of a 25 MHz MPS2 (virtual time at the timer's clock).
fn hop_cost(ticks: u64, icount: bool) -> u32 {
    let cost = if icount {
        ticks * INSTRUCTIONS_PER_TICK
    } else {
        ticks
    };
    cost.min(u64::from(u32::MAX)) as u32
}

/// Timer ticks spent per stage, summed over the hops that produced a frame.
#[derive(Default)]
struct Profile {
    ticks: [u64; Stage::ALL.len()],
    hops: u64,
}

impl Profile {
    /// One plain-text line on the semihosting console (the bench parses it):
    /// `avp-profile unit=instructions hops=N window=… fft=… … total=…`, means per hop.
    fn report(&self, icount: bool) {
        use core::fmt::Write;
        let Ok(mut out) = cortex_m_semihosting::hio::hstdout() else {
            return;
        };
        let unit = if icount {
            "instructions"
        } else {
            "cycles25mhz"
        };
        let per_hop = |t: u64| hop_cost(t / self.hops.max(1), icount);
        let _ = write!(out, "\navp-profile unit={unit} hops={}", self.hops);
        for (stage, &t) in Stage::ALL.iter().zip(&self.ticks) {
            let _ = write!(out, " {}={}", stage.name(), per_hop(t));
        }
        let _ = writeln!(out, " total={}", per_hop(self.ticks.iter().sum()));
    }
}

/// Reads the timer at each stage boundary.
struct StageTicks<'a> {
    clock: &'a mut Clock,
    last: u64,
    profile: &'a mut Profile,
}

impl StageTimer for StageTicks<'_> {
    fn end(&mut self, stage: Stage) {
        let now = self.clock.ticks();
        self.profile.ticks[stage as usize] += now - self.last;
        self.last = now;
    }
}

/// Timestamps of each hop's first sample on the sample clock (exactly 10 ms apart), anchored
/// to edge time at the first hop and again whenever arrival drifts away (stall, fast mode).
#[derive(Default)]
struct HopStamps {
    next: Option<u64>,
}

impl HopStamps {
    fn next(&mut self, arrived_us: u64) -> u64 {
        let by_arrival = arrived_us.saturating_sub(HOP_US);
        let stamp = match self.next {
            Some(expected) if expected.abs_diff(by_arrival) < REANCHOR_US => expected,
            _ => by_arrival,
        };
        self.next = Some(stamp + HOP_US);
        stamp
    }
}

/// The frame being sent, byte by byte as the UART accepts them.
#[derive(Default)]
struct Transmitter {
    frame: Option<(WireFrame, usize)>,
}

impl Transmitter {
    /// Sends what the UART takes now; true while something is still pending.
    fn pump(&mut self, uart: &mut Uart0, core: &mut Firmware) -> bool {
        loop {
            let (frame, sent) = match &mut self.frame {
                Some(f) => f,
                None => match core.pop_tx() {
                    Some(f) => self.frame.insert((f, 0)),
                    None => return false,
                },
            };
            while let Some(&byte) = frame.get(*sent) {
                if !uart.try_write(byte) {
                    return true;
                }
                *sent += 1;
            }
            self.frame = None;
        }
    }
}

fn exit(ok: bool) -> ! {
    use cortex_m_semihosting::debug;
    debug::exit(if ok {
        debug::EXIT_SUCCESS
    } else {
        debug::EXIT_FAILURE
    });
    loop {
        cortex_m::asm::wfi();
    }
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    defmt::error!("panic: {}", defmt::Display2Format(info));
    exit(false)
}

#[defmt::panic_handler]
fn defmt_panic() -> ! {
    exit(false)
}
