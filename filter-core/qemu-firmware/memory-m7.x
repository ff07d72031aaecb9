/* A Cortex-M7 of the STM32H7 class (2 MiB flash, 1 MiB RAM) as QEMU's mps2-an500 runs it:
   code and the blob in ZBT SSRAM1 at 0x0 (4 MiB in QEMU, limited here to the H7's 2 MiB
   flash), data and stack in ZBT SSRAM2/3 at 0x20000000 (4 MiB, limited to 1 MiB). The
   limits make a build that would not fit the H7 fail to link (flash) or overflow (RAM). */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 2048K
  RAM   : ORIGIN = 0x20000000, LENGTH = 1024K
}
