/* Host-side repair for grbl-sim (ours, not GRBL's): it runs the firmware's main loop and its
 * interrupt handlers in two threads, and both save, clear and restore the emulated status register
 * (SREG) around the same flags (system_set_exec_state_flag). When the threads interleave
 *   main: save SREG=I, cli      handler: save SREG=0, cli      main: restore I      handler: restore 0
 * the interrupt-enable bit stays clear for good: the stepper timer never fires again and the
 * platter freezes mid-move while the firmware still answers '?' with Run (seen in CI: 25 s and
 * more, and a homing cycle that never ended). A single-core AVR cannot get there, since a handler
 * never runs inside the main loop's critical section, and the firmware's own critical sections are
 * a few instructions long. So when the bit has been clear for 1 ms of simulated time (16,000
 * ticks at 16 MHz), this sets it again, as the restore the lost interleaving would have done.
 * Called from the simulator's tick (simulate_hardware), on the thread that runs the handlers. */
#include <stdint.h>
#include "avr/io.h"
#include "avr/interrupt.h"

#define LAYERSCAN_SREG_STUCK_TICKS 16000u

unsigned long layerscan_sreg_repairs = 0;

void layerscan_sreg_watchdog(void) {
  static uint32_t cleared = 0;
  if (io.sreg & SEI) { cleared = 0; return; }
  if (++cleared >= LAYERSCAN_SREG_STUCK_TICKS) {
    io.sreg |= SEI;
    cleared = 0;
    layerscan_sreg_repairs++;
  }
}
