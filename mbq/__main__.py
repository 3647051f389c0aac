from mbq.entry import main

main()
