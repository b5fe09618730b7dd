"""The DLPC350's status bytes and the pattern LUT validation result, decoded bit by bit (DLPU010)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["HardwareStatus", "SystemStatus", "MainStatus", "Status", "ValidationResult"]


@dataclass(frozen=True)
class HardwareStatus:
    """Hardware status (command 0x1A 0x0A), decoded."""

    raw: int

    @property
    def initialized(self) -> bool:
        """bit 0: internal initialization succeeded."""
        return bool(self.raw & 0x01)

    @property
    def incompatible_controller_or_dmd(self) -> bool:
        """bit 1: the controller and the DMD don't match."""
        return bool(self.raw & 0x02)

    @property
    def dmd_reset_controller_error(self) -> bool:
        """bit 2: multiple overlapping bias or reset operations accessing the same DMD block."""
        return bool(self.raw & 0x04)

    @property
    def forced_swap_error(self) -> bool:
        """bit 3"""
        return bool(self.raw & 0x08)

    @property
    def sequencer_abort(self) -> bool:
        """bit 6: the sequencer detected an error condition that caused an abort."""
        return bool(self.raw & 0x40)

    @property
    def sequencer_error(self) -> bool:
        """bit 7"""
        return bool(self.raw & 0x80)

    @property
    def errors(self) -> list[str]:
        out = []
        if not self.initialized:
            out.append("internal initialization error")
        if self.incompatible_controller_or_dmd:
            out.append("incompatible controller or DMD")
        if self.dmd_reset_controller_error:
            out.append("DMD reset controller error (overlapping bias or reset operations on one DMD block)")
        if self.forced_swap_error:
            out.append("forced swap error")
        if self.sequencer_abort:
            out.append("sequencer abort (the sequencer detected an error condition)")
        if self.sequencer_error:
            out.append("sequencer error")
        return out


@dataclass(frozen=True)
class SystemStatus:
    """System status (command 0x1A 0x0B), decoded."""

    raw: int

    @property
    def memory_test_passed(self) -> bool:
        """bit 0: internal memory test passed."""
        return bool(self.raw & 0x01)

    @property
    def errors(self) -> list[str]:
        return [] if self.memory_test_passed else ["internal memory test failed"]


@dataclass(frozen=True)
class MainStatus:
    """Main status (command 0x1A 0x0C), decoded."""

    raw: int

    @property
    def dmd_parked(self) -> bool:
        """bit 0: the DMD micromirrors are parked."""
        return bool(self.raw & 0x01)

    @property
    def sequencer_running(self) -> bool:
        """bit 1: the sequencer is running normally."""
        return bool(self.raw & 0x02)

    @property
    def buffer_frozen(self) -> bool:
        """bit 2: the frame buffer is frozen (no buffer swaps)."""
        return bool(self.raw & 0x04)

    @property
    def gamma_correction(self) -> bool:
        """bit 3: gamma correction enabled."""
        return bool(self.raw & 0x08)


@dataclass(frozen=True)
class Status:
    """The three status bytes together."""

    hardware: HardwareStatus
    system: SystemStatus
    main: MainStatus

    @property
    def errors(self) -> list[str]:
        return self.hardware.errors + self.system.errors

    def summary(self) -> str:
        m = self.main
        state = [("sequencer running" if m.sequencer_running else "sequencer stopped"),
                 ("DMD parked" if m.dmd_parked else "DMD not parked"),
                 ("buffer frozen" if m.buffer_frozen else "buffer not frozen")]
        errors = "; ".join(self.errors) or "no errors"
        return f"{', '.join(state)}; {errors} (hardware 0x{self.hardware.raw:02X}, system 0x{self.system.raw:02X}, " \
               f"main 0x{m.raw:02X})"


@dataclass(frozen=True)
class ValidationResult:
    """Result of the pattern LUT validation (command 0x1A 0x1A read, bit 7 clear)."""

    raw: int

    _BITS = ((0x01, "the exposure or frame period settings are invalid"),
             (0x02, "the pattern numbers in the LUT are invalid"),
             (0x04, "continuous trigger out 1 request or overlapping black sectors"),
             (0x08, "post vector not inserted before an externally triggered vector"),
             (0x10, "frame period and exposure differ by less than 230 µs"))

    @property
    def ok(self) -> bool:
        return (self.raw & 0x1F) == 0

    @property
    def problems(self) -> list[str]:
        return [text for bit, text in self._BITS if self.raw & bit]
