//! avp edge firmware for the Seeed XIAO nRF52840 Sense.
//!
//! A thin board layer over [`avp_edge::firmware::Firmware`]: the on-board PDM microphone
//! (P1.00 clock, P0.16 data, powered from P1.10) at 16 kHz fills 10 ms buffers; each buffer
//! runs through the core inside the PDM callback (timed with the DWT cycle counter), and a
//! USB CDC-ACM task moves frames and host commands. The core lives behind a blocking mutex;
//! when the USB side falls behind, the core's bounded queue drops frames and counts them —
//! audio capture never waits for USB.
#![no_std]
#![no_main]

use core::cell::RefCell;

use avp_edge::firmware::{BoardInfo, Firmware};
use avp_edge::{HOP_LEN, HOP_US};
use avp_protocol::edge_link::CostUnit;
use cortex_m::peripheral::DWT;
use defmt_rtt as _;
use embassy_executor::Spawner;
use embassy_futures::select::{select, Either};
use embassy_nrf::gpio::{Level, Output, OutputDrive};
use embassy_nrf::pdm::{self, Pdm, SamplerState};
use embassy_nrf::usb::vbus_detect::HardwareVbusDetect;
use embassy_nrf::usb::{self as nrf_usb, Driver};
use embassy_nrf::{bind_interrupts, peripherals};
use embassy_sync::blocking_mutex::raw::CriticalSectionRawMutex;
use embassy_sync::blocking_mutex::Mutex;
use embassy_sync::signal::Signal;
use embassy_time::{Instant, Timer};
use embassy_usb::class::cdc_acm::{CdcAcmClass, State};
use embassy_usb::{Builder, UsbDevice};
use panic_probe as _;
use static_cell::StaticCell;

bind_interrupts!(struct Irqs {
    USBD => nrf_usb::InterruptHandler<peripherals::USBD>;
    CLOCK_POWER => nrf_usb::vbus_detect::InterruptHandler;
    PDM => pdm::InterruptHandler<peripherals::PDM>;
});

/// USB ids the host's `--port auto` looks for (pid.codes open-hardware VID).
const USB_VID: u16 = 0x1209;
const USB_PID: u16 = 0xA7E0;

type UsbDriver = Driver<'static, HardwareVbusDetect>;
type Core = Mutex<CriticalSectionRawMutex, RefCell<Firmware>>;

static CORE: StaticCell<Core> = StaticCell::new();
/// Raised by the audio side when frames are queued, so the USB task wakes at once.
static TX_READY: Signal<CriticalSectionRawMutex, ()> = Signal::new();

#[embassy_executor::main]
async fn main(spawner: Spawner) {
    let mut config = embassy_nrf::config::Config::default();
    // USB needs the crystal; it also gives the microphone its accurate 16 kHz.
    config.hfclk_source = embassy_nrf::config::HfclkSource::ExternalXtal;
    let p = embassy_nrf::init(config);
    enable_cycle_counter();

    let core: &'static Core = CORE.init(Mutex::new(RefCell::new(Firmware::new(BoardInfo {
        board: "xiao-nrf52840-sense",
        cost_unit: CostUnit::Cycles,
    }))));
    core.lock(|c| c.borrow_mut().boot(now_us()));

    let driver = Driver::new(p.USBD, Irqs, HardwareVbusDetect::new(Irqs));
    let (usb, class) = usb_device(driver);
    spawner.spawn(usb_task(usb).expect("usb task"));
    spawner.spawn(link_task(class, core).expect("link task"));

    // The microphone needs its power pin high before the PDM clock starts.
    let _mic_power = Output::new(p.P1_10, Level::High, OutputDrive::HighDrive);
    let mut pdm_config = pdm::Config::default();
    pdm_config.frequency = pdm::Frequency::_1280k;
    pdm_config.ratio = pdm::Ratio::Ratio80; // 1.28 MHz / 80 = 16 kHz
    pdm_config.gain_left = fixed::types::I7F1::from_num(10);
    let mut pdm = Pdm::new(p.PDM, Irqs, p.P1_00, p.P0_16, pdm_config);
    let mut buffers = [[0i16; HOP_LEN]; 2];
    let mut hop_start = now_us();
    let result = pdm
        .run_task_sampler(&mut buffers, |hop| {
            let arrived = now_us();
            // The buffer just filled covers the last 10 ms; its first sample is that old.
            let t_first = arrived.saturating_sub(HOP_US).max(hop_start);
            hop_start = arrived;
            let start = DWT::cycle_count();
            core.lock(|c| {
                let mut c = c.borrow_mut();
                c.audio_hop(hop, t_first);
                c.hop_cost(DWT::cycle_count().wrapping_sub(start));
                c.tick(arrived);
            });
            TX_READY.signal(());
            SamplerState::Sampled
        })
        .await;
    defmt::error!("PDM stopped: {}", defmt::Debug2Format(&result));
}

fn now_us() -> u64 {
    Instant::now().as_micros()
}

fn enable_cycle_counter() {
    // SAFETY: called once at boot, before anything else uses the core peripherals.
    let mut cp = unsafe { cortex_m::Peripherals::steal() };
    cp.DCB.enable_trace();
    cp.DWT.enable_cycle_counter();
}

fn usb_device(
    driver: UsbDriver,
) -> (
    UsbDevice<'static, UsbDriver>,
    CdcAcmClass<'static, UsbDriver>,
) {
    let mut config = embassy_usb::Config::new(USB_VID, USB_PID);
    config.manufacturer = Some("avp");
    config.product = Some("avp edge (XIAO nRF52840 Sense)");
    config.serial_number = Some("avp-edge-0001");
    config.max_power = 100;
    config.max_packet_size_0 = 64;

    static CONFIG_DESC: StaticCell<[u8; 256]> = StaticCell::new();
    static BOS_DESC: StaticCell<[u8; 256]> = StaticCell::new();
    static CONTROL_BUF: StaticCell<[u8; 64]> = StaticCell::new();
    static STATE: StaticCell<State> = StaticCell::new();
    let mut builder = Builder::new(
        driver,
        config,
        CONFIG_DESC.init([0; 256]),
        BOS_DESC.init([0; 256]),
        &mut [],
        CONTROL_BUF.init([0; 64]),
    );
    let class = CdcAcmClass::new(&mut builder, STATE.init(State::new()), 64);
    (builder.build(), class)
}

#[embassy_executor::task]
async fn usb_task(mut usb: UsbDevice<'static, UsbDriver>) -> ! {
    usb.run().await
}

/// Frames out, commands in, while a host has the port open; frames queued while no host
/// listens are dropped by the core's bounded queue and show up as sequence gaps.
#[embassy_executor::task]
async fn link_task(class: CdcAcmClass<'static, UsbDriver>, core: &'static Core) -> ! {
    let (mut tx, mut rx) = class.split();
    let mut buf = [0u8; 64];
    loop {
        tx.wait_connection().await;
        defmt::info!("host connected");
        loop {
            // Drain what is queued, 64-byte packets at a time.
            while let Some(frame) = core.lock(|c| c.borrow_mut().pop_tx()) {
                for packet in frame.chunks(64) {
                    if tx.write_packet(packet).await.is_err() {
                        break;
                    }
                }
            }
            match select(
                rx.read_packet(&mut buf),
                select(TX_READY.wait(), Timer::after_millis(5)),
            )
            .await
            {
                Either::First(Ok(n)) => core.lock(|c| c.borrow_mut().receive(&buf[..n], now_us())),
                Either::First(Err(_)) => break,
                Either::Second(_) => {}
            }
        }
        defmt::info!("host disconnected");
    }
}
