# facetrack rig configuration (rig.config.RigConfig). Copy to /etc/facetrack/rig.yaml and edit.
# Every key is optional except `calibration`; a misspelt key is an error. Relative paths are
# relative to this file. Check it with:  python -c "from rig.config import load_rig_config as l; print(l('rig.yaml'))"

projector:
  backend: dlpc350            # simulated | dlpc350 | display
  serial: null                # USB serial of the LightCrafter 4500 when there are several (`rig devices`)
  transport: usb              # usb: the projector over USB HID (hidapi)
                              # emulated: no projector (dry runs): the fake HID transport and an emulated
                              #   DLPC350 holding the patterns in flash; with no timer and no cable, each
                              #   camera frame pulses TRIG_IN_1, then triggers the camera (software trigger)
  source: flash               # flash: the packed frame is stored in the projector's flash (TI GUI)
                              # video: the host shows it on the projector's HDMI input (needs framebuffer)
  flash_images: [0]           # flash image index of each frame of three 8-bit patterns (G, R, B planes)
  bit_depth: 8                # 8 (>= 8333 µs per pattern) or 7 (>= 4500 µs)
  leds: white
  exposure_us: 8333           # display time of each pattern
  period_us: 8333             # pattern to pattern; equal to exposure_us, or >= 230 µs longer (black fill)
  framebuffer: null           # /dev/fbN of the projector's video input (video source, display backend)
  refresh_hz: 60
  usb_timeout_s: 2.0

camera:
  backend: basler             # simulated | genicam | basler | uvc
  serial: null                # camera serial number; null takes the first camera found
  gentl_producer: null        # genicam backend: the maker's GenTL producer, e.g. /opt/pylon/lib/gentlproducer/gtl/ProducerU3V.cti
  device_class: null          # basler: one pylon transport layer, BaslerUsb | BaslerGigE | BaslerCamEmu (pylon's
                              #   camera emulator, dry runs with projector.transport: emulated); null asks them
                              #   all (GigE enumeration broadcasts a discovery packet on every interface)
  emulator_images: null       # BaslerCamEmu: a folder of camera images it replays in name order (fringe sets,
                              #   pattern 0, 1, 2, 0, ...), each of camera.size
  size: null                  # [width, height] to set on the camera; it must be the calibration's camera size
  exposure_us: 8000           # at most projector.exposure_us, or the camera sees the next pattern
  gain: 1.0                   # factor; set on the camera in dB
  pixel_format: Mono8
  frame_timeout_s: 1.0

trigger:
  mode: hardware              # hardware: a cable from the projector's trigger output to the camera
                              # software: projector driven as a display, camera synced in software (UVC)
  projector_output: TRIG_OUT_1  # pulses at the start of every pattern (TRIG_OUT_2: once per set)
  camera_line: Line1          # the camera's opto-isolated input the cable goes to (SFNC TriggerSource)
  activation: RisingEdge
  inverted: false
  delay_us: 0.0               # rising-edge delay of TRIG_OUT_1, -20.05 .. +2.787 µs
  settle_ms: 60               # software mode only

patterns: null                # pattern specification (JSON/YAML); null = the built-in three-step set
calibration: /etc/facetrack/calibration.yaml

# A dry run of the service without any hardware (`rig serve --rig-config dry-run.yaml`; HARDWARE_TEST_PLAN.md, 0):
#   projector: {backend: dlpc350, transport: emulated}
#   camera: {backend: basler, device_class: BaslerCamEmu, emulator_images: frames, size: [640, 480]}
#   calibration: calibration.yaml
