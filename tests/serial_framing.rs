//! Framing of serial protocol 1 (docs/daq.md, Serial protocol): CRC, COBS, the streaming decoder.

use msmd::daq::serial::framing::{
    cobs_decode, cobs_encode, crc16, encode_frame, Decoder, Event, FrameError, MAX_FRAME,
    MAX_PAYLOAD,
};
use msmd::rng::Rng;

#[test]
fn crc16_ccitt_false_check_value() {
    assert_eq!(crc16(b"123456789"), 0x29B1);
    assert_eq!(crc16(b""), 0xFFFF, "init 0xFFFF, xorout 0");
}

fn round_trip(payload: &[u8]) {
    let mut frame = [0u8; MAX_FRAME];
    let n = encode_frame(payload, &mut frame).unwrap();
    assert_eq!(frame[n - 1], 0, "frame ends in the delimiter");
    assert!(
        frame[..n - 1].iter().all(|&b| b != 0),
        "no zero inside a frame: {payload:02x?}"
    );
    let mut d = Decoder::new();
    let events: Vec<Event> = frame[..n].iter().map(|&b| d.push(b)).collect();
    assert_eq!(events[n - 1], Event::Frame);
    assert!(events[..n - 1].iter().all(|e| *e == Event::Pending));
    assert_eq!(d.payload(), payload);
}

#[test]
fn cobs_round_trips_including_zero_payloads_and_the_longest() {
    let mut rng = Rng::new(11);
    for len in 0..=MAX_PAYLOAD {
        round_trip(&vec![0u8; len]);
        round_trip(&vec![0xFFu8; len]);
        let random: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
        round_trip(&random);
    }
    // Raw COBS over longer runs (the 254-byte block boundary) round-trips too.
    for len in [253usize, 254, 255, 508, 600] {
        let data: Vec<u8> = (0..len).map(|i| (i % 7) as u8).collect();
        let mut enc = vec![0u8; len + len / 254 + 1];
        let n = cobs_encode(&data, &mut enc);
        assert!(enc[..n].iter().all(|&b| b != 0));
        let mut dec = vec![0u8; len];
        let m = cobs_decode(&enc[..n], &mut dec).unwrap();
        assert_eq!(&dec[..m], &data[..]);
    }
}

#[test]
fn oversized_payload_is_refused() {
    let mut frame = [0u8; MAX_FRAME];
    assert_eq!(
        encode_frame(&[1u8; MAX_PAYLOAD + 1], &mut frame),
        Err(FrameError::TooLong)
    );
}

#[test]
fn a_flipped_byte_is_a_crc_or_cobs_error() {
    let mut rng = Rng::new(5);
    let payload: Vec<u8> = (0..12).map(|_| rng.next_u64() as u8).collect();
    let mut frame = [0u8; MAX_FRAME];
    let n = encode_frame(&payload, &mut frame).unwrap();
    for i in 0..n - 1 {
        for x in [0x01u8, 0x80, 0xFF] {
            let mut bad = frame;
            bad[i] ^= x;
            let mut d = Decoder::new();
            let last = bad[..n].iter().map(|&b| d.push(b)).last().unwrap();
            assert_ne!(last, Event::Frame, "byte {i} ^ {x:#x} went unnoticed");
        }
    }
}

#[test]
fn decoder_survives_random_bytes_and_resyncs_at_the_next_delimiter() {
    let mut rng = Rng::new(42);
    let mut d = Decoder::new();
    let mut frame = [0u8; MAX_FRAME];
    let mut resynced = 0;
    for round in 0..2000 {
        // Garbage of random length, with or without zeros, including runs longer
        // than any frame.
        let len = (rng.next_u64() % 300) as usize;
        for _ in 0..len {
            let b = if round % 2 == 0 {
                rng.next_u64() as u8
            } else {
                (rng.next_u64() as u8) | 1
            };
            let _ = d.push(b);
        }
        let payload: Vec<u8> = (0..(rng.next_u64() % 65) as usize)
            .map(|_| rng.next_u64() as u8)
            .collect();
        let n = encode_frame(&payload, &mut frame).unwrap();
        // The delimiter ends whatever garbage came before; the next frame is clean.
        let _ = d.push(0);
        let mut got = None;
        for &b in &frame[..n] {
            if d.push(b) == Event::Frame {
                got = Some(d.payload().to_vec());
            }
        }
        assert_eq!(got.as_deref(), Some(&payload[..]), "round {round}");
        resynced += 1;
    }
    assert_eq!(resynced, 2000);
}

#[test]
fn frames_per_cycle_are_16_and_11_bytes_as_docs_wiring_md_budgets() {
    use msmd::daq::serial::protocol::{DeviceMsg, HostMsg};
    let mut payload = [0u8; MAX_PAYLOAD];
    let mut frame = [0u8; MAX_FRAME];
    let n = DeviceMsg::Sample {
        seq: u32::MAX,
        adc: -1,
        dac_applied: u16::MAX,
        status: 0xFF,
    }
    .encode(&mut payload);
    assert_eq!(encode_frame(&payload[..n], &mut frame).unwrap(), 16);
    let n = HostMsg::Command {
        seq: u32::MAX,
        dac: u16::MAX,
    }
    .encode(&mut payload);
    assert_eq!(encode_frame(&payload[..n], &mut frame).unwrap(), 11);
}
