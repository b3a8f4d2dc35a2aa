from giga_tof_cl.cli import main

main()
